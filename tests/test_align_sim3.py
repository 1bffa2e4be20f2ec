"""Sim(3) alignment (guidance/align.py): exact recovery, robustness to outliers, pose transforms."""

import numpy as np
import pytest

from guidance.align import Sim3, ransac_umeyama, umeyama
from guidance.rotations import random_rotation


def _random_sim3(rng):
    return Sim3(float(rng.uniform(0.1, 10.0)), random_rotation(rng), rng.normal(0, 5, 3))


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_random_sim3_to_1e9(seed):
    rng = np.random.default_rng(seed)
    truth = _random_sim3(rng)
    src = rng.normal(0, 2, (40, 3))
    fit = umeyama(src, truth.apply(src))
    assert abs(fit.scale - truth.scale) < 1e-9 * truth.scale
    assert np.abs(fit.R - truth.R).max() < 1e-9
    assert np.abs(fit.t - truth.t).max() < 1e-9 * max(1.0, np.abs(truth.t).max())
    assert fit.rms < 1e-9
    assert np.linalg.det(fit.R) == pytest.approx(1.0)


def test_umeyama_without_scale_is_rigid():
    rng = np.random.default_rng(7)
    truth = Sim3(1.0, random_rotation(rng), rng.normal(size=3))
    src = rng.normal(size=(10, 3))
    dst = truth.apply(src) + rng.normal(0, 1e-3, (10, 3))
    fit = umeyama(src, dst, with_scale=False)
    assert fit.scale == 1.0
    assert np.abs(fit.R - truth.R).max() < 1e-2
    assert 0 < fit.rms < 3e-3


def test_umeyama_handles_a_reflection_in_the_data_with_a_proper_rotation():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    dst = src * np.array([1, 1, -1])  # a mirror: no rotation explains it
    fit = umeyama(src, dst)
    assert np.linalg.det(fit.R) == pytest.approx(1.0)
    assert fit.rms > 0.1


@pytest.mark.parametrize("bad", [np.zeros((2, 3)), np.zeros((5, 2))])
def test_umeyama_rejects_too_few_or_malformed_points(bad):
    with pytest.raises(ValueError):
        umeyama(bad, bad)


def test_umeyama_rejects_collinear_points():
    src = np.outer(np.arange(5.0), [1, 2, 3])
    with pytest.raises(ValueError, match="collinear"):
        umeyama(src, src)


def test_ransac_ignores_outliers():
    rng = np.random.default_rng(11)
    truth = _random_sim3(rng)
    src = rng.normal(0, 1, (50, 3))
    dst = truth.apply(src) + rng.normal(0, 1e-4 * truth.scale, (50, 3))
    bad = rng.choice(50, 12, replace=False)
    dst[bad] += rng.normal(0, 3 * truth.scale, (12, 3))
    plain = umeyama(src, dst)
    robust = ransac_umeyama(src, dst, seed=0)
    assert not robust.inliers[bad].any()
    assert robust.inliers.sum() == 38
    assert abs(robust.scale - truth.scale) < 1e-3 * truth.scale
    assert np.abs(robust.R - truth.R).max() < 1e-3
    assert robust.rms < plain.rms / 100
    again = ransac_umeyama(src, dst, seed=0)
    assert np.array_equal(again.inliers, robust.inliers) and again.scale == robust.scale


def test_transform_cam_from_world_moves_centres_and_keeps_projections():
    rng = np.random.default_rng(5)
    sim = _random_sim3(rng)
    R = random_rotation(rng)
    t = rng.normal(size=3)
    cam_from_world = np.concatenate([R, t[:, None]], 1)
    new = sim.transform_cam_from_world(cam_from_world)
    centre = -R.T @ t
    new_centre = -new[:, :3].T @ new[:, 3]
    assert np.allclose(new_centre, sim.apply(centre))
    assert np.allclose(new[:, :3] @ new[:, :3].T, np.eye(3))
    X = rng.normal(size=(6, 3)) + 3
    p_old = X @ R.T + t
    p_new = sim.apply(X) @ new[:, :3].T + new[:, 3]
    assert np.allclose(p_new, sim.scale * p_old)  # same camera-frame rays, scaled depths
    stack = sim.transform_cam_from_world(np.stack([cam_from_world, cam_from_world]))
    assert stack.shape == (2, 3, 4) and np.allclose(stack[1], new)


def test_inverse_and_matrix_round_trip():
    rng = np.random.default_rng(9)
    sim = _random_sim3(rng)
    p = rng.normal(size=(4, 3))
    assert np.allclose(sim.inverse().apply(sim.apply(p)), p)
    h = np.c_[p, np.ones(4)] @ sim.matrix().T
    assert np.allclose(h[:, :3], sim.apply(p))


def test_align_poses_recovers_sim3_from_poses_with_planar_centres():
    from guidance.align import align_poses

    rng = np.random.default_rng(21)
    truth = _random_sim3(rng)
    poses = []
    for i in range(8):  # centres on a small plane (forward-facing), orientations varied a little
        R = random_rotation(np.random.default_rng(100 + i))
        C = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0])
        poses.append(np.concatenate([R, (-R @ C)[:, None]], 1))
    src = np.stack(poses)
    dst = truth.transform_cam_from_world(src)
    fit = align_poses(src, dst)
    assert abs(fit.scale - truth.scale) < 1e-9 * truth.scale
    assert np.abs(fit.R - truth.R).max() < 1e-9
    assert np.abs(fit.t - truth.t).max() < 1e-8
    assert fit.rms < 1e-8
    assert np.allclose(fit.transform_cam_from_world(src), dst)
