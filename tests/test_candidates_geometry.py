"""Candidate poses: the mean camera frame, the grid, the semi-cylinder, orientation offsets (pure geometry)."""

import numpy as np
import pytest

from server.pipeline.candidates import (
    KIND_ARC,
    KIND_GRID,
    CandidateConfig,
    focus_depth,
    make_candidates,
    mean_camera,
    mean_rotation,
    moved,
    offset_rotation,
    positions_in_frame,
    turned,
)
from server.pipeline.geometry import camera_center, look_at, project, rotation_about_axis, viewing_direction


def _forward_facing(n_x=6, n_y=5, spacing=0.1, depth=3.0, seed=0):
    """Basis cameras on a jittered grid in the z=0 plane, all looking roughly at a subject at (0, 0, depth)."""
    rng = np.random.default_rng(seed)
    poses = []
    for y in np.arange(n_y) - (n_y - 1) / 2:
        for x in np.arange(n_x) - (n_x - 1) / 2:
            c = np.array([x * spacing, y * spacing, 0.0]) + rng.normal(0, 0.01, 3)
            poses.append(look_at(c, np.array([0, 0, depth]) + rng.normal(0, 0.05, 3)))
    return np.stack(poses)


def _random_rigid(seed):
    rng = np.random.default_rng(seed)
    R = rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi))
    t = rng.normal(size=3) * 5
    return R, t


def test_mean_rotation_of_symmetric_pair_is_identity():
    axis = np.array([0.3, -1.0, 0.2])
    Rs = np.stack([rotation_about_axis(axis, 0.4), rotation_about_axis(axis, -0.4)])
    np.testing.assert_allclose(mean_rotation(Rs), np.eye(3), atol=1e-9)


def test_mean_camera_of_copies_is_the_camera():
    pose = look_at(np.array([1.0, 2.0, -3.0]), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(mean_camera(np.stack([pose] * 4)), pose, atol=1e-9)


def test_default_has_at_least_200_candidates():
    cands = make_candidates(_forward_facing(), near=1.5, far=8.0)
    assert len(cands) == CandidateConfig().count >= 200
    assert set(cands.kind) == {KIND_GRID, KIND_ARC}
    R = cands.cam_from_world[:, :, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


def test_grid_spans_basis_extent_with_margin_in_mean_plane():
    basis = _forward_facing()
    config = CandidateConfig(margin=0.2, orientation="mean")
    cands = make_candidates(basis, near=1.5, far=8.0, config=config)
    local_basis = positions_in_frame(cands.mean_cam_from_world, camera_center(basis))
    grid = cands.kind == KIND_GRID
    local = positions_in_frame(cands.mean_cam_from_world, camera_center(cands.cam_from_world[grid]))
    np.testing.assert_allclose(local[:, 2], 0.0, atol=1e-9)  # in the mean camera's x-y plane
    for axis in (0, 1):
        lo, hi = local_basis[:, axis].min(), local_basis[:, axis].max()
        margin = (hi - lo) * 0.2
        assert local[:, axis].min() == pytest.approx(lo - margin, abs=1e-9)
        assert local[:, axis].max() == pytest.approx(hi + margin, abs=1e-9)
    nx, ny = config.grid
    assert cands.grid_shape == (ny, nx)
    assert cands.step == pytest.approx(max(np.diff(cands.grid_x).max(), np.diff(cands.grid_y).max()))
    # the (0, 0) offset keeps the mean orientation; the cell index is where the position is on the grid
    zero = grid & (cands.yaw_deg == 0) & (cands.pitch_deg == 0)
    assert zero.sum() == nx * ny
    np.testing.assert_allclose(
        cands.cam_from_world[zero][:, :, :3],
        np.broadcast_to(cands.mean_cam_from_world[:, :3], (nx * ny, 3, 3)),
        atol=1e-9,
    )
    xy = cands.grid_coordinates(cands.cam_from_world[grid])
    np.testing.assert_allclose(xy[:, 0], cands.grid_x[cands.cell[grid][:, 1]], atol=1e-9)
    np.testing.assert_allclose(xy[:, 1], cands.grid_y[cands.cell[grid][:, 0]], atol=1e-9)


def test_offsets_turn_right_and_tilt_up():
    pose = look_at(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    x_axis, y_axis = pose[0, :3], pose[1, :3]  # world directions of the camera's right and down
    right = viewing_direction(turned(pose, 10, 0))
    up = viewing_direction(turned(pose, 0, 10))
    assert right @ x_axis == pytest.approx(np.sin(np.radians(10)))
    assert up @ y_axis == pytest.approx(-np.sin(np.radians(10)))
    np.testing.assert_allclose(camera_center(turned(pose, 7, -3)), camera_center(pose), atol=1e-12)
    np.testing.assert_allclose(offset_rotation(0, 0), np.eye(3))
    np.testing.assert_allclose(camera_center(moved(pose, [0.1, -0.2, 0.3])), [0.1, -0.2, 0.3], atol=1e-12)


def test_arc_looks_at_subject_at_constant_radius():
    basis = _forward_facing()
    cands = make_candidates(basis, near=1.5, far=8.0, config=CandidateConfig(arc=(7, 3), arc_span_deg=120))
    arc = cands.kind == KIND_ARC
    assert arc.sum() == 21
    subject = cands.subject_world
    assert cands.focus_depth == pytest.approx(focus_depth(1.5, 8.0))
    mean_c = camera_center(cands.mean_cam_from_world)
    assert np.linalg.norm(subject - mean_c) == pytest.approx(cands.focus_depth)
    local_subject = positions_in_frame(cands.mean_cam_from_world, subject)
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    for pose in cands.cam_from_world[arc]:
        local = positions_in_frame(cands.mean_cam_from_world, camera_center(pose))
        d = local - local_subject
        assert np.hypot(d[0], d[2]) == pytest.approx(cands.focus_depth, rel=1e-6)
        uv, z = project(K, pose, subject[None])
        np.testing.assert_allclose(uv[0], [50, 40], atol=1e-6)  # the subject is in the middle of the frame
        assert z[0] > 0
    assert cands.arc_angles_deg.min() == pytest.approx(-60) and cands.arc_angles_deg.max() == pytest.approx(60)


def test_default_arc_follows_basis_angular_extent():
    basis = _forward_facing(spacing=0.2, depth=3.0)
    cands = make_candidates(basis, near=2.0, far=6.0)
    rel = positions_in_frame(cands.mean_cam_from_world, camera_center(basis)) - positions_in_frame(
        cands.mean_cam_from_world, cands.subject_world
    )
    seen = np.degrees(np.arctan2(rel[:, 0], -rel[:, 2]))
    assert cands.arc_angles_deg.min() < seen.min() and cands.arc_angles_deg.max() > seen.max()
    assert cands.arc_angles_deg.max() - cands.arc_angles_deg.min() < 60


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_candidates_move_with_the_world(seed):
    """A rigid change of world coordinates changes the candidates the same way (nothing depends on the world axes)."""
    basis = _forward_facing(seed=seed)
    R, t = _random_rigid(seed)
    old_from_new = np.concatenate([R, t[:, None]], axis=1)  # x_old = R x_new + t
    basis_new = basis.copy()
    basis_new[:, :, :3] = basis[:, :, :3] @ R
    basis_new[:, :, 3] = basis[:, :, 3] + np.einsum("nij,j->ni", basis[:, :, :3], t)
    a = make_candidates(basis, near=1.5, far=8.0)
    b = make_candidates(basis_new, near=1.5, far=8.0)
    expected = a.cam_from_world.copy()
    expected[:, :, :3] = a.cam_from_world[:, :, :3] @ old_from_new[:, :3]
    expected[:, :, 3] = a.cam_from_world[:, :, 3] + np.einsum("nij,j->ni", a.cam_from_world[:, :, :3], t)
    np.testing.assert_allclose(b.cam_from_world, expected, atol=1e-8)


def test_single_line_capture_still_gives_a_grid():
    poses = np.stack([look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, 1.0])) for x in np.linspace(-1, 1, 5)])
    cands = make_candidates(poses, near=1.0, far=4.0, config=CandidateConfig(grid=(5, 3)))
    assert np.isfinite(cands.cam_from_world).all()
    assert len(np.unique(np.round(cands.grid_y, 9))) == 3


def test_automatic_offsets_follow_the_field_of_view_and_the_orientation_spread():
    from server.pipeline.candidates import auto_offsets, field_of_view_deg

    fov = field_of_view_deg(np.array([[400.0, 0, 250], [0, 400.0, 190], [0, 0, 1]]), 500, 380)
    assert fov[0] == pytest.approx(2 * np.degrees(np.arctan(250 / 400)))
    parallel = np.stack(
        [
            look_at(np.array([x, y, 0.0]), np.array([x, y, 1.0]))
            for x in np.linspace(-1, 1, 4)
            for y in np.linspace(-0.5, 0.5, 3)
        ]
    )
    converging = _forward_facing(spacing=0.3, depth=2.0)
    small = auto_offsets(parallel, fov)
    large = auto_offsets(converging, fov)
    assert small[0] == (0.0, 0.0) and len(small) == len(large) == 5
    assert small[2][0] == pytest.approx(0.03 * fov[0], abs=0.01)  # parallel cameras: only a few % of the view
    assert large[2][0] > small[2][0] + 2  # converging cameras cover more turning
    assert all(1.0 <= abs(v) <= 10.0 for o in large[1:] for v in o if v)
    cands = make_candidates(converging, 1.5, 8.0, fov_deg=fov)
    assert sorted(set(np.round(cands.yaw_deg[cands.kind == KIND_GRID], 6))) == sorted({-large[2][0], 0.0, large[2][0]})
    assert cands.extra["offsets_deg"] == [list(o) for o in large]


def test_local_orientation_follows_the_basis_views():
    from server.pipeline.geometry import rotation_error_deg

    basis = _forward_facing(n_x=5, n_y=3, spacing=0.25, depth=2.0)  # converging on the subject
    cands = make_candidates(
        basis, 1.5, 8.0, CandidateConfig(grid=(5, 3), margin=0.0, offsets_deg=((0.0, 0.0),), arc=(0, 0))
    )
    # with no margin the grid positions sit on the (jittered) basis centres: the orientation is close to theirs
    for pose in cands.cam_from_world:
        nearest = basis[np.argmin(np.linalg.norm(camera_center(basis) - camera_center(pose), axis=1))]
        assert rotation_error_deg(pose[:, :3], nearest[:, :3]) < 4.0
    mean_err = rotation_error_deg(cands.cam_from_world[:, :, :3], cands.mean_cam_from_world[:, :3]).max()
    assert mean_err > 6.0  # the corners turn towards the subject, unlike the mean orientation
    parallel = np.stack(
        [
            look_at(np.array([x, y, 0.0]), np.array([x, y, 1.0]))
            for x in np.linspace(-1, 1, 4)
            for y in np.linspace(-0.5, 0.5, 3)
        ]
    )
    flat = make_candidates(parallel, 1.0, 5.0, CandidateConfig(grid=(4, 3), offsets_deg=((0.0, 0.0),), arc=(0, 0)))
    assert rotation_error_deg(flat.cam_from_world[:, :, :3], np.eye(3)).max() < 1e-6
