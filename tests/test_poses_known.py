"""Known-pose path (phone AR poses): triangulate with the poses fixed -> metric points and depth bounds;
--refine bundle-adjusts from noisy poses towards the truth and keeps the originals, and is rejected (the given poses
stay) when leave-out renderings do not show it helps: exact poses, or a lens absorbed into the poses."""

import copy
import json
import shutil

import cv2
import numpy as np
import pytest

from guidance.align import align_poses
from server.cli import main as cli_main
from server.commands.poses import refinement_line
from server.errors import VantageError
from server.pipeline import pose_refinement  # (owns the REFINE_* settings)
from server.pipeline.geometry import (
    camera_center,
    mean_camera_spacing,
    perturb_poses,
    project,
    rotation_about_axis,
    rotation_error_deg,
)
from server.pipeline.poses import shift_record, triangulate_known_poses
from server.pipeline.refine_check import check_refinement, probe_indices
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
    assert info["reliable"] is True and info["mean_reprojection_error_px"] < 1.0
    assert (tmp_path / "work" / "colmap.log").stat().st_size > 0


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

    def err(P):
        return (
            np.median(np.linalg.norm(camera_center(P) - camera_center(T), axis=1)),
            np.median(rotation_error_deg(P[:, :, :3], T[:, :, :3])),
        )

    (cn, rn), (cf, rf) = err(N), err(F)
    assert cf < 0.7 * cn and rf < 0.5 * rn  # (in the noisy poses' frame: its gauge is off by the mean noise)
    aligned = align_poses(F, T).transform_cam_from_world(F)  # up to the gauge, the noise is gone
    assert np.median(rotation_error_deg(aligned[:, :, :3], T[:, :, :3])) < 0.1 * rn
    assert np.allclose(np.array(out.views[0].extra["ar_cam_from_world"]), N[0])
    info = out.extra["known_pose_triangulation"]
    ref = info["refinement"]
    assert info["refined"] is True and ref["kept"] is True and ref["reason"].startswith("kept")
    assert ref["gain_db"] > ref["threshold_db"] > 0 and ref["anchor_gain_db"] > -ref["anchor_allowed_loss_db"]
    # the shift is reported in the scene's units: this scene is metric, so metres
    assert info["refined_shift_units"] == "m" and 0 < info["refined_shift_median"] <= info["refined_shift_max"]
    assert "refined_shift_m_median" not in info
    line = refinement_line(info)
    assert line.startswith("pose refinement kept") and " m (median" in line


def test_refining_exact_poses_is_rejected_or_changes_nothing_measurable(truth, tmp_path):
    out = triangulate_known_poses(_without_structure(truth), tmp_path / "work", refine=True)
    info = out.extra["known_pose_triangulation"]
    ref = info["refinement"]
    T = np.stack([v.cam_from_world for v in truth.views])
    F = np.stack([v.cam_from_world for v in out.views])
    if info["refined"]:
        assert ref["proposed"]["refined_turn_deg_max"] < 0.05
        assert ref["proposed"]["refined_shift_rel_spacing_median"] < 0.01
    else:  # rejected: the given poses, bit for bit, and no "original pose" copies
        assert np.array_equal(F, T) and "ar_cam_from_world" not in out.views[0].extra
        assert ref["reason"].startswith("rejected") and "refined_shift_median" not in info
        assert refinement_line(info).startswith("pose refinement rejected, original poses kept")
    # the lens term fitted for a pinhole scene stays near zero (the synthetic camera has no distortion)
    assert ref["lens"]["refined"] is True and abs(ref["lens"]["fitted_params"][0][0]) < 0.01


def _radially_distorted(image: np.ndarray, K: np.ndarray, k1: float) -> np.ndarray:
    """The photo a lens with radial distortion ``k1`` takes of the pinhole ``image`` (each distorted pixel looks
    where its undistorted ray lands; OpenCV's pixel centres are integers, COLMAP's half-integers)."""
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    h, w = image.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K_cv, np.array([k1, 0.0, 0.0, 0.0]), P=K_cv).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(image, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def test_a_lens_the_scene_does_not_know_is_fitted_not_absorbed_into_the_poses(truth, tmp_path, monkeypatch):
    """Photos with radial distortion (k1 = 0.05, ~5 px at the corners) and a scene that says pinhole: an adjustment
    with a pinhole camera turns the exact poses to absorb the lens, looks more consistent and is rejected at the
    given poses; the default adjustment fits the lens and leaves the poses where they were."""
    folder = tmp_path / "lens"
    shutil.copytree(truth.root, folder)
    scene = _without_structure(read_scene(folder))
    for i, view in enumerate(scene.views):
        path = scene.image_path(i)
        cv2.imwrite(str(path), _radially_distorted(cv2.imread(str(path)), view.camera.K, 0.05))
    T = np.stack([v.cam_from_world for v in scene.views])  # (as read back from scene.json)
    monkeypatch.setattr(pose_refinement, "REFINE_UPSAMPLE_BELOW", 0)  # features at the photos' size: 3x faster here
    monkeypatch.setattr(pose_refinement, "REFINE_FREE_RADIAL", False)
    monkeypatch.setattr(pose_refinement, "REFINE_ROUNDS", 1)
    out = triangulate_known_poses(scene, tmp_path / "pinhole", refine=True)
    ref = out.extra["known_pose_triangulation"]["refinement"]
    assert ref["proposed"]["refined_turn_deg_median"] > 0.1  # the lens went into the poses
    assert ref["kept"] is False and ref["anchor_gain_db"] < -ref["anchor_allowed_loss_db"]  # far from the given poses
    assert np.array_equal(np.stack([v.cam_from_world for v in out.views]), T)
    monkeypatch.setattr(pose_refinement, "REFINE_FREE_RADIAL", True)
    monkeypatch.setattr(pose_refinement, "REFINE_ROUNDS", 2)
    out = triangulate_known_poses(scene, tmp_path / "radial", refine=True)
    ref = out.extra["known_pose_triangulation"]["refinement"]
    assert ref["lens"]["fitted_params"][0][0] == pytest.approx(0.05, rel=0.2)
    assert ref["proposed"]["refined_turn_deg_median"] < 0.03
    assert rotation_error_deg(np.stack([v.cam_from_world for v in out.views])[:, :, :3], T[:, :, :3]).max() < 0.05


def test_the_check_keeps_better_poses_and_rejects_worse_ones(truth):
    T = np.stack([v.cam_from_world for v in truth.views])
    noisy = copy.deepcopy(truth)
    for v, m in zip(noisy.views, perturb_poses(T, 0.02 * mean_camera_spacing(camera_center(T)), 0.5, seed=3)):
        v.cam_from_world = m
    better = check_refinement(noisy, truth)
    assert better.kept and better.gain_db > 2.0 and len(better.probes) == 3 and better.size == (256, 192)
    worse = check_refinement(truth, noisy)
    assert not worse.kept and worse.gain_db < 0 and worse.reason.startswith("rejected")
    same = check_refinement(truth, copy.deepcopy(truth))
    assert not same.kept and same.gain_db == 0.0
    few = copy.deepcopy(truth)
    few.views = few.views[:5]
    assert not check_refinement(few, few).kept


def test_probes_are_spread_over_the_inner_views():
    grid = np.array([[x, y, 0.0] for y in range(5) for x in range(6)])  # a 6 x 5 capture grid
    idx = probe_indices(grid, 5)
    assert len(set(idx)) == 5
    centre = grid.mean(0)
    r = np.linalg.norm(grid - centre, axis=1)
    assert all(r[i] <= np.quantile(r, 0.75) + 1e-9 for i in idx)  # never a corner view
    chosen = grid[idx]
    gaps = np.linalg.norm(chosen[:, None] - chosen[None], axis=2)[np.triu_indices(5, 1)]
    assert gaps.min() >= 1.0


@pytest.mark.parametrize("units, expected", [("metric", "m"), ("up-to-scale", "up-to-scale (scene units)")])
def test_the_refined_shift_is_in_the_scene_units(units, expected):
    before = np.stack([np.c_[np.eye(3), [-x, 0.0, 0.0]] for x in range(5)])  # centres 1 unit apart on the x axis
    after = before.copy()
    after[:, 0, 3] -= 0.02  # every centre 0.02 units further along x
    rec = shift_record(before, after, units)
    assert rec["refined_shift_units"] == expected
    assert rec["refined_shift_median"] == pytest.approx(0.02) and rec[
        "refined_shift_rel_spacing_median"
    ] == pytest.approx(0.02)
    assert rec["refined_turn_deg_max"] == pytest.approx(0.0, abs=1e-6)
    assert not any(k.startswith("refined_shift_m_") for k in rec)


def test_cli_known_poses_writes_points_and_bounds(truth, tmp_path, capsys):
    folder = tmp_path / "phone"
    shutil.copytree(truth.root, folder)
    (folder / "points3D.npy").unlink()
    doc = json.loads((folder / "scene.json").read_text())
    doc.pop("bounds")
    for im in doc["images"]:
        im.pop("bounds")
    (folder / "scene.json").write_text(json.dumps(doc))
    assert cli_main(["poses", "--scene", str(folder), "--refine"]) == 0
    printed = capsys.readouterr().out
    assert "points" in printed
    scene = read_scene(folder)
    assert scene.bounds is not None and all(v.bounds for v in scene.views)
    # exact poses: the CLI says what the refinement did and why, and scene.json keeps the record
    ref = scene.extra["known_pose_triangulation"]["refinement"]
    verdict = "kept" if ref["kept"] else "rejected, original poses kept"
    assert f"pose refinement {verdict}: leave-out PSNR" in printed and ref["reason"] in printed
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


def test_the_adjustment_sees_the_lens_the_scene_gives():
    """A scene's lens model reaches COLMAP (triangulation and adjustment through it, held fixed); a scene without
    one gets a pinhole camera, or for a refinement a radial term starting at zero."""
    from server.pipeline.poses import _colmap_camera
    from server.pipeline.scene import Camera

    K = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
    fox = _colmap_camera(Camera(K, 640, 480, {"model": "OPENCV", "params": [0.058, -0.08, 0.001, 0.0]}), 1, True)
    assert fox.model.name == "OPENCV"
    assert list(fox.params) == pytest.approx([500, 500, 320, 240, 0.058, -0.08, 0.001, 0])
    assert _colmap_camera(Camera(K, 640, 480), 2, False).model.name == "PINHOLE"
    free = _colmap_camera(Camera(K, 640, 480), 3, True)
    assert free.model.name == "SIMPLE_RADIAL" and list(free.params) == pytest.approx([500, 320, 240, 0])
    K2 = K.copy()
    K2[1, 1] = 510.0
    assert _colmap_camera(Camera(K2, 640, 480), 4, True).model.name == "OPENCV"  # fx != fy keeps both
    with pytest.raises(VantageError, match="distortion parameters"):
        _colmap_camera(Camera(K, 640, 480, {"model": "RADIAL", "params": [0.1]}), 5, False)
