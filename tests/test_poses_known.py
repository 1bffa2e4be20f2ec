"""Known-pose path (phone AR poses): triangulate with the poses fixed -> metric points and depth bounds;
--refine bundle-adjusts from noisy poses towards the truth and keeps the originals."""
import copy
import json
import shutil

import numpy as np
import pytest

from server.cli import main as cli_main
from server.errors import VantageError
from server.pipeline.geometry import camera_center, project, rotation_about_axis, rotation_error_deg
from server.pipeline.poses import triangulate_known_poses
from server.pipeline.scene import read_scene
from server.pipeline.synthetic import make_scene, make_world


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("truth"), seed=0, n_views=10, width=320, height=240)


def _without_structure(scene):
    s = copy.deepcopy(scene)
    s.points_world, s.bounds = None, None
    for v in s.views:
        v.bounds = None
    return s


def test_triangulated_points_are_metric_and_on_the_surfaces(truth, tmp_path):
    out = triangulate_known_poses(_without_structure(truth), tmp_path / "work")
    assert out.units == "metric" and out.points_world.shape[0] > 100
    for a, b in zip(out.views, truth.views):  # poses untouched
        assert np.array_equal(a.cam_from_world, b.cam_from_world)
    # every triangulated point lies on the rendered surface: its depth in view 0 matches the true depth map
    world = make_world(0)
    view = truth.views[0]
    _, depth = world.render(view.camera.K, view.cam_from_world, 320, 240)
    uv, z = project(view.camera.K, view.cam_from_world, out.points_world)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)
    u, v = uv[inside].astype(int).T
    rel = np.abs(z[inside] / depth[v, u] - 1)
    assert inside.sum() > 50 and np.median(rel) < 0.01
    # depth bounds in metres, close to the true ones
    assert out.bounds.near == pytest.approx(truth.bounds.near, rel=0.25)
    assert out.bounds.far == pytest.approx(truth.bounds.far, rel=0.25)
    info = out.extra["known_pose_triangulation"]
    assert info["reliable"] is True and info["mean_reprojection_error_px"] < 1.0 and (tmp_path / "work" / "colmap.log").stat().st_size > 0


def test_refine_moves_noisy_ar_poses_towards_the_truth_and_keeps_the_originals(truth, tmp_path):
    rng = np.random.default_rng(0)
    noisy = _without_structure(truth)
    for v in noisy.views:  # AR drift: 1 cm and 0.5 degree per view
        R = rotation_about_axis(rng.normal(size=3), np.radians(0.5)) @ v.cam_from_world[:, :3]
        C = camera_center(v.cam_from_world) + rng.normal(0, 0.01, 3)
        v.cam_from_world = np.c_[R, -R @ C]
    out = triangulate_known_poses(noisy, tmp_path / "work", refine=True)
    T = np.stack([v.cam_from_world for v in truth.views])
    N = np.stack([v.cam_from_world for v in noisy.views])
    F = np.stack([v.cam_from_world for v in out.views])
    err = lambda P: (np.median(np.linalg.norm(camera_center(P) - camera_center(T), axis=1)),
                     np.median(rotation_error_deg(P[:, :, :3], T[:, :, :3])))
    (cn, rn), (cf, rf) = err(N), err(F)
    assert cf < 0.7 * cn and rf < 0.5 * rn
    assert np.allclose(np.array(out.views[0].extra["ar_cam_from_world"]), N[0])
    assert out.extra["known_pose_triangulation"]["refined"] is True


def test_cli_known_poses_writes_points_and_bounds(truth, tmp_path, capsys):
    folder = tmp_path / "phone"
    shutil.copytree(truth.root, folder)
    (folder / "points3D.npy").unlink()
    doc = json.loads((folder / "scene.json").read_text())
    doc.pop("bounds")
    for im in doc["images"]:
        im.pop("bounds")
    (folder / "scene.json").write_text(json.dumps(doc))
    assert cli_main(["poses", "--scene", str(folder)]) == 0
    assert "points" in capsys.readouterr().out
    scene = read_scene(folder)
    assert scene.bounds is not None and all(v.bounds for v in scene.views)
    assert (folder / "points3D.npy").is_file() and (folder / "known_poses" / "colmap.log").is_file()


def test_known_poses_error_cases(truth, tmp_path):
    one = _without_structure(truth)
    one.views = one.views[:1]
    with pytest.raises(VantageError, match="at least 2 views"):
        triangulate_known_poses(one, tmp_path / "a")
    wrong = _without_structure(truth)
    rng = np.random.default_rng(1)
    for v in wrong.views:  # poses that do not fit the images at all
        R = rotation_about_axis(rng.normal(size=3), rng.uniform(0.5, 2.5))
        v.cam_from_world = np.c_[R, rng.normal(0, 2, 3)]
    out = triangulate_known_poses(wrong, tmp_path / "b")  # a few chance points: flagged, never passed on silently
    info = out.extra["known_pose_triangulation"]
    assert info["reliable"] is False and "track length" in info["unreliable"]
    wrong.views = wrong.views[:4]
    for v in wrong.views:
        v.cam_from_world = np.c_[np.eye(3), rng.normal(0, 50, 3)]  # far away: nothing triangulates
    with pytest.raises(VantageError, match="do not fit the images|3D points"):
        triangulate_known_poses(wrong, tmp_path / "c")


def test_spatial_matching_with_the_known_positions(truth, tmp_path):
    out = triangulate_known_poses(_without_structure(truth), tmp_path / "work", matcher="spatial")
    info = out.extra["known_pose_triangulation"]
    assert info["reliable"] is True and info["points"] > 100
    assert out.bounds.near == pytest.approx(truth.bounds.near, rel=0.25)
