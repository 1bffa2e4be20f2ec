"""Localization against a scene with known poses (server/pipeline/locate.py, `vantage locate`): a photo from a
pose nobody captured is placed where it was taken; a photo of something else is refused with its match count."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.pipeline.geometry import camera_center, look_at, rotation_error_deg
from server.pipeline.locate import localize, map_from_scene
from server.pipeline.synthetic import default_K, make_scene, make_world

ROOT = Path(__file__).resolve().parents[1]
W, H = 320, 240


@pytest.fixture(scope="module")
def scene_and_map(tmp_path_factory):
    folder = tmp_path_factory.mktemp("locate-scene")
    scene = make_scene(folder, n_views=12, width=W, height=H, points=200)
    return folder, scene, map_from_scene(scene)


def _query_pose():
    world = make_world(0)
    return look_at(np.array([0.75, -0.2, -0.4]), world.subject_point + np.array([0.3, 0.0, 0.0]))  # off the grid


def test_a_new_photo_is_placed_where_it_was_taken(scene_and_map, tmp_path):
    _, _, world_map = scene_and_map
    truth = _query_pose()
    K = default_K(W, H)
    rgb = make_world(0).render(K, truth, W, H, supersample=2)[0]
    rgb = np.clip(rgb.astype(np.float32) * 1.3, 0, 255).astype(np.uint8)  # and brighter than the basis views
    loc = localize(world_map, rgb, K)
    assert loc.success, loc.message
    centre_err = np.linalg.norm(camera_center(loc.cam_from_world) - camera_center(truth))
    assert centre_err < 0.03 and rotation_error_deg(loc.cam_from_world[:3, :3], truth[:3, :3]) < 0.5
    assert loc.inliers >= 30
    # it says how far off it is likely to be: small here, and not far below the real error
    assert loc.centre_std_m is not None and 0 < loc.centre_std_m < 0.03 and centre_err < 3 * loc.centre_std_m + 0.002


def test_fewer_points_make_a_less_certain_centre(scene_and_map):
    """The uncertainty follows the evidence: the same photo against a quarter of the map's points is less sure."""
    _, _, world_map = scene_and_map
    truth = _query_pose()
    K = default_K(W, H)
    rgb = make_world(0).render(K, truth, W, H, supersample=2)[0]
    full = localize(world_map, rgb, K)
    cropped = rgb.copy()
    cropped[:, : W // 2] = 0  # half the photo blacked out: fewer matches, all on one side
    cropped[: H // 2] = 0
    part = localize(world_map, cropped, K, min_inliers=10)
    assert full.success and part.success, (full.message, part.message)
    assert part.inliers < full.inliers and part.centre_std_m > full.centre_std_m


def test_a_photo_of_something_else_is_refused(scene_and_map):
    _, _, world_map = scene_and_map
    rng = np.random.default_rng(5)
    noise = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (0, 0), 1.5)
    loc = localize(world_map, noise, default_K(W, H))
    assert not loc.success and loc.cam_from_world is None
    assert loc.message.startswith("could not localize:") and "matches" in loc.message


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "server", "locate", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )


def test_vantage_locate_prints_the_pose_in_the_scene_frame(scene_and_map, tmp_path):
    folder, _, _ = scene_and_map
    truth = _query_pose()
    K = default_K(W, H)
    photo = tmp_path / "query.jpg"
    cv2.imwrite(str(photo), cv2.cvtColor(make_world(0).render(K, truth, W, H, supersample=2)[0], cv2.COLOR_RGB2BGR))
    out = _cli(folder, photo, "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["format"] == "vantage.locate/1" and len(doc["photos"]) == 1
    row = doc["photos"][0]
    assert row["success"] and row["inliers"] >= 30
    assert np.linalg.norm(camera_center(np.asarray(row["cam_from_world"])) - camera_center(truth)) < 0.03
    text = _cli(folder, photo)
    assert text.returncode == 0 and "localized" in text.stdout and "inliers" in text.stdout


def test_vantage_locate_bad_input_is_one_line(scene_and_map, tmp_path):
    folder, _, _ = scene_and_map
    missing = _cli(folder, tmp_path / "nope.jpg")
    assert missing.returncode != 0 and "Traceback" not in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1 and "does not exist" in missing.stderr
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"not an image")
    bad = _cli(folder, junk)
    assert bad.returncode != 0 and "not a readable" in bad.stderr and "Traceback" not in bad.stderr
    badk = _cli(folder, junk, "--K", "1,2")
    assert badk.returncode != 0 and "--K" in badk.stderr
    noscene = _cli(tmp_path / "no-scene", junk)
    assert noscene.returncode != 0 and "Traceback" not in noscene.stderr
