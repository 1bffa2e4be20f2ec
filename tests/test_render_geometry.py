"""Plane homographies (Eq. 4.2), the two warp back-ends, and back-to-front compositing with known alphas."""

import numpy as np
import pytest
import torch

from server.pipeline.geometry import look_at, project
from server.pipeline.homography import plane_homographies, warp_cv2, warp_torch
from server.pipeline.mpi import MPISet, alphas_from_distribution
from server.pipeline.render import _render_torch, blend_weights, composite_over, render_views

K = np.array([[80.0, 0, 32], [0, 80.0, 24], [0, 0, 1]])


def _apply(H, uv):
    p = np.c_[uv, np.ones(len(uv))] @ H.T
    return p[:, :2] / p[:, 2:3], p[:, 2]


@pytest.mark.parametrize("plane_in", ["a", "b"])
def test_plane_homography_maps_plane_points(plane_in):
    rng = np.random.default_rng(0)
    a = look_at([0.1, -0.05, 0.0], [0.0, 0.0, 4.0])
    b = look_at([-0.3, 0.2, 0.1], [0.1, 0.0, 4.0])
    plane_cam = a if plane_in == "a" else b
    depths = np.array([2.0, 3.5, 7.0])
    H = plane_homographies(K, a, K, b, depths, plane_in=plane_in)
    for d, z in enumerate(depths):
        # points on the plane z = depth of the plane's camera
        uv = rng.uniform([0, 0], [64, 48], (20, 2))
        rays = np.c_[uv, np.ones(20)] @ np.linalg.inv(K).T
        X_cam = rays * z
        R, t = plane_cam[:, :3], plane_cam[:, 3]
        X_world = (X_cam - t) @ R
        ua, za = project(K, a, X_world)
        ub, zb = project(K, b, X_world)
        mapped, w = _apply(H[d], ua)
        np.testing.assert_allclose(mapped, ub, atol=1e-6)
        assert np.all(w > 0)  # in front of both cameras


def test_homography_w_negative_behind_camera():
    a = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    b = look_at([0.0, 0.0, 0.0], [0.0, 0.0, -1.0])  # looks the other way: the plane is behind it
    H = plane_homographies(K, b, K, a, [3.0], plane_in="b")[0]
    _, w = _apply(H, np.array([[32.0, 24.0], [1.0, 1.0]]))
    assert np.all(w < 0)
    out = warp_cv2(np.full((48, 64, 3), 200, np.uint8), H, 64, 48)
    assert out.max() == 0


def test_cv2_and_torch_warps_agree():
    rng = np.random.default_rng(1)
    img = rng.random((48, 64, 4)).astype(np.float32)
    a = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 4.0])
    b = look_at([0.2, 0.1, 0.0], [0.0, 0.0, 4.0])
    H = plane_homographies(K, a, K, b, [3.0, 5.0], plane_in="a")
    ref = np.stack([warp_cv2(img, h, 64, 48) for h in H])
    got = (
        warp_torch(
            torch.from_numpy(img).permute(2, 0, 1)[None].expand(2, -1, -1, -1).contiguous(), torch.from_numpy(H), 64, 48
        )
        .permute(0, 2, 3, 1)
        .numpy()
    )
    inner = np.s_[:, 4:-4, 4:-4]  # borders differ by the back-ends' edge handling only
    assert np.abs(ref[inner] - got[inner]).mean() < 2e-3


def test_alphas_make_composite_weights_equal_the_distribution():
    rng = np.random.default_rng(2)
    p = rng.random((6, 5, 7))
    p /= p.sum(0, keepdims=True)
    alpha = alphas_from_distribution(torch.from_numpy(p)).numpy()
    D = len(p)
    weights = np.stack([alpha[d] * np.prod(1 - alpha[d + 1 :], axis=0) for d in range(D)])
    np.testing.assert_allclose(weights, p, atol=1e-9)
    np.testing.assert_allclose(alpha[0], 1.0)  # the back plane is opaque


def _tiny_mpi(colors, alphas, pose, depths, size=(16, 12)):
    W, H = size
    D = len(colors)
    rgba = np.zeros((D, H, W, 4), np.uint8)
    for d in range(D):
        rgba[d, ..., :3] = colors[d]
        rgba[d, ..., 3] = alphas[d]
    Kt = np.array([[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1]])
    return MPISet([rgba], np.asarray([depths], float), Kt[None], np.asarray(pose)[None], ["v"], {}), Kt


def test_compositing_known_alphas_matches_hand_computation():
    pose = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 5.0])
    colors = [(200, 40, 10), (10, 220, 30), (0, 0, 250)]  # back, middle, front
    alphas = [255, 128, 64]
    mpis, Kt = _tiny_mpi(colors, alphas, pose, [8.0, 4.0, 2.0])
    a = np.array(alphas) / 255.0
    c = np.array(colors, float)
    hand = c[2] * a[2] + c[1] * a[1] * (1 - a[2]) + c[0] * a[0] * (1 - a[1]) * (1 - a[2])
    out = render_views(mpis, Kt, pose, 16, 12)
    np.testing.assert_allclose(out.rgb[0, 6, 8], hand, atol=1.0)
    np.testing.assert_allclose(out.coverage[0, 6, 8], 1.0, atol=1e-3)
    rgb, acc = composite_over(c[:, None] / 255.0, a[:, None])
    np.testing.assert_allclose(rgb[0] * 255.0, hand, atol=1e-9)
    # the torch (accelerator) path computes the same composite
    rgb_t = np.zeros((1, 12, 16, 3), np.uint8)
    cov_t = np.zeros((1, 12, 16), np.float32)
    idx, w = blend_weights(mpis, pose[None], 1)
    _render_torch(mpis, Kt[None], pose[None], 16, 12, idx, w, torch.device("cpu"), 4, rgb_t, cov_t)
    np.testing.assert_allclose(rgb_t[0, 6, 8], hand, atol=1.0)


def test_semi_transparent_mpi_reports_partial_coverage():
    pose = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 5.0])
    mpis, Kt = _tiny_mpi([(100, 100, 100), (50, 50, 50)], [0, 128], pose, [8.0, 4.0])
    out = render_views(mpis, Kt, pose, 16, 12)
    np.testing.assert_allclose(out.coverage[0, 6, 8], 128 / 255.0, atol=2e-3)
    np.testing.assert_allclose(out.rgb[0, 6, 8], 50, atol=1.0)  # colour normalised by the coverage
