"""Structure from motion on the synthetic scene (real pycolmap): poses recovered to the benchmark's tolerances
after a Sim(3), outputs written, repeatable with a seed, AR alignment makes it metric, and the CLI."""

import json
import shutil

import numpy as np
import pytest

from benchmarks.poses import compare
from server.cli import main as cli_main
from server.pipeline.geometry import camera_center
from server.pipeline.poses import estimate_poses
from server.pipeline.scene import read_scene
from server.pipeline.synthetic import make_scene

N_VIEWS, WIDTH, HEIGHT = 12, 320, 240


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("truth"), seed=0, n_views=N_VIEWS, width=WIDTH, height=HEIGHT)


@pytest.fixture(scope="module")
def sfm(truth, tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm")
    calls = []
    scene = estimate_poses(truth.root / "images", out, seed=0, progress=lambda stage, f: calls.append((stage, f)))
    scene.extra["_progress_calls"] = calls  # (not written: the scene was written before)
    return scene, out


def test_progress_reports_every_stage_monotonically(sfm):
    calls = sfm[0].extra["_progress_calls"]
    stages = [s for s, _ in calls]
    assert [s for i, s in enumerate(stages) if i == 0 or stages[i - 1] != s] == [
        "images",
        "features",
        "matching",
        "mapping",
        "quality",
        "done",
    ]
    fractions = [f for _, f in calls]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and 0 <= fractions[0] < 0.05


def test_synthetic_poses_recovered_after_sim3(truth, sfm):
    scene, _ = sfm
    assert len(scene.views) == N_VIEWS and not scene.unregistered
    err = compare(scene, truth)
    assert err["compared"] == N_VIEWS
    assert err["rot_err_deg_median"] <= 0.3
    assert err["center_err_rel_median"] <= 0.01
    assert err["rot_err_deg_max"] <= 1.0
    # intrinsics: the focal length was guessed (no EXIF) and refined by bundle adjustment
    assert scene.views[0].camera.K[0, 0] == pytest.approx(truth.views[0].camera.K[0, 0], rel=0.03)


def test_outputs_written(sfm):
    scene, out = sfm
    doc = json.loads((out / "scene.json").read_text())
    assert doc["units"] == "up-to-scale" and doc["source"] == "colmap"
    assert doc["poses_quality"]["reliable"] is True and doc["poses_quality"]["registered"] == N_VIEWS
    assert all("bounds" in im for im in doc["images"])
    assert 0 < doc["bounds"]["near"] < doc["bounds"]["far"]
    assert (out / "sparse" / "0" / "images.bin").is_file() and (out / "points3D.npy").is_file()
    log = (out / "colmap.log").read_text()
    assert "global" in log.lower() and len(log) > 1000  # COLMAP's own log went to the file
    back = read_scene(out)  # images resolve relative to the scene folder
    assert len(back.views) == N_VIEWS and back.points_world.shape[0] > 100


def test_depth_bounds_match_truth_up_to_scale(truth, sfm):
    from guidance.align import umeyama

    scene, _ = sfm
    sim = umeyama(scene.centers, truth.centers)
    near = np.array([v.bounds.near for v in scene.views]) * sim.scale
    far = np.array([v.bounds.far for v in scene.views]) * sim.scale
    t_near = np.array([v.bounds.near for v in truth.views])
    t_far = np.array([v.bounds.far for v in truth.views])
    assert np.median(np.abs(near / t_near - 1)) < 0.25
    assert np.median(np.abs(far / t_far - 1)) < 0.25


@pytest.mark.slow
def test_same_seed_same_poses(truth, sfm, tmp_path):
    scene, _ = sfm
    again = estimate_poses(truth.root / "images", tmp_path / "again", seed=0)
    assert [v.name.split("/")[-1] for v in again.views] == [v.name.split("/")[-1] for v in scene.views]
    diff = max(np.abs(a.cam_from_world - b.cam_from_world).max() for a, b in zip(again.views, scene.views))
    assert diff < 1e-9


@pytest.mark.slow
def test_ar_centres_make_the_scene_metric_and_a_mismatch_is_flagged(truth, tmp_path):
    ar = {f"view_{i:03d}.png": c for i, c in enumerate(truth.centers)}
    scene = estimate_poses(truth.root / "images", tmp_path / "metric", seed=0, ar_centres=ar)
    assert scene.units == "metric" and scene.extra["metric_from_ar"]["applied"]
    assert scene.extra["poses_quality"]["ar_residual_rel"] < 0.01
    centre_err = np.linalg.norm(scene.centers - truth.centers, axis=1)
    assert np.median(centre_err) < 0.01  # metres, on a 0.8 m grid
    assert json.loads((tmp_path / "metric" / "scene.json").read_text())["units"] == "metric"

    shuffled = dict(zip(ar, np.random.default_rng(0).permutation(list(ar.values()))))
    bad = estimate_poses(truth.root / "images", tmp_path / "mismatch", seed=0, ar_centres=shuffled, ordered=True)
    quality = bad.extra["poses_quality"]
    assert quality["reliable"] is False and "AR poses" in quality["unreliable"]
    # every repair was tried (sequential matching for an ordered input, the other mapper, a focal from the first
    # pass) and none could fix poses that disagree with the AR poses; the model is reported, not passed on silently
    assert [a["attempt"] for a in quality["attempts"]] == [
        "first",
        "sequential-matching",
        "other-mapper",
        "focal-from-first-pass",
        "view-graph-calibration",
    ]
    doc = json.loads((tmp_path / "mismatch" / "scene.json").read_text())
    assert doc["poses_quality"]["reliable"] is False and doc["poses_quality"]["reasons"]


def test_cli_sfm(truth, tmp_path, capsys):
    images = tmp_path / "photos"
    shutil.copytree(truth.root / "images", images)
    (images / "readme.txt").write_text("not a photo")
    rc = cli_main(["poses", str(images), "-o", str(tmp_path / "out"), "--ar-scene", str(truth.root)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "12 images" in out and "metric" in out and "skipped readme.txt: not an image file" in out
    scene = read_scene(tmp_path / "out")
    assert len(scene.views) == N_VIEWS and scene.extra["skipped"][0]["name"] == "readme.txt"
    assert scene.units == "metric" and scene.extra["metric_from_ar"]["applied"]
    centres = camera_center(np.stack([v.cam_from_world for v in scene.views]))
    assert np.median(np.linalg.norm(centres - truth.centers, axis=1)) < 0.01  # metres


def test_sequential_matching_with_loop_pairs(truth, tmp_path):
    scene = estimate_poses(truth.root / "images", tmp_path / "seq", seed=0, matcher="sequential", focal_px=288.0)
    assert len(scene.views) == N_VIEWS
    assert scene.extra["colmap"]["matcher"] == "sequential" and scene.extra["colmap"]["focal_prior"] == "given"
    assert scene.views[0].camera.K[0, 0] == pytest.approx(288.0, rel=0.01)
    quality = scene.extra["poses_quality"]
    assert quality["reliable"] and quality["neighbour_jumps"] == []  # ordered input: the jump check ran
    err = compare(scene, truth)
    assert err["rot_err_deg_median"] <= 0.3 and err["center_err_rel_median"] <= 0.01
    assert (tmp_path / "seq" / "database.loop_pairs.txt").read_text().split() == ["view_000.png", "view_011.png"]


def test_exif_focal_prior_is_used(truth, tmp_path):
    from PIL import Image

    folder = tmp_path / "jpegs"
    folder.mkdir()
    for view in truth.views:
        exif = Image.Exif()
        exif[0x010F], exif[0x0110] = "Vantage", "Synthetic"
        exif.get_ifd(0x8769)[0xA405] = 32  # 35 mm equivalent focal length
        Image.open(truth.root / view.name).save(
            folder / (view.name.split("/")[-1][:-4] + ".jpg"), exif=exif, quality=95
        )
    scene = estimate_poses(folder, tmp_path / "out", seed=0)
    assert scene.extra["colmap"]["focal_prior"] == "exif"
    assert len(scene.views) == N_VIEWS
    err = compare(scene, truth)
    assert err["rot_err_deg_median"] <= 0.3 and err["center_err_rel_median"] <= 0.01
