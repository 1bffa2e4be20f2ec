"""MPIs of small exact scenes: a textured plane renders like the perfect single-plane MPI, a basis pose reproduces
its view, coverage drops to 0 where no MPI sees."""

import copy

import numpy as np
import pytest

from server.pipeline.image_metrics import psnr, ssim
from server.pipeline.mpi import build_mpis
from server.pipeline.render import render_views
from tests.mpi_scenes import PLANES, H, K, W, plane_scene, translation_pose


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    scene, world = plane_scene(tmp_path_factory.mktemp("plane"))
    mpis = build_mpis(scene, planes=PLANES, neighbors=4, use_cache=False)
    return scene, world, mpis


def test_plane_scene_renders_like_the_perfect_mpi(plane):
    scene, world, mpis = plane
    oracle = copy.copy(mpis)  # all the opacity on plane 4 (depth 3, the truth) and each view's own colour
    oracle.rgba = []
    for i in range(len(scene.views)):
        rgba = np.zeros_like(np.asarray(mpis.rgba[i]))
        rgba[..., :3] = scene.load_image(i)[None]
        rgba[4, ..., 3] = 255
        oracle.rgba.append(rgba)
    oracle._levels = {}
    np.testing.assert_allclose(1.0 / mpis.depths[0, 4], 1.0 / 3.0, atol=1e-9)
    targets = [translation_pose(0.05, 0.04, 0.1), translation_pose(-0.07, 0.02, -0.05, yaw_deg=2.0)]
    for pose in targets:
        truth, _ = world.render(K, pose, W, H)
        ours = render_views(mpis, K, pose, W, H)
        perfect = render_views(oracle, K, pose, W, H)
        inner = np.s_[6:-6, 6:-6]  # away from the frustum edges, where opaque back planes of ours show
        p_ours, p_perfect = psnr(ours.rgb[0][inner], truth[inner]), psnr(perfect.rgb[0][inner], truth[inner])
        assert p_perfect > 30.0  # the check itself is meaningful
        assert p_ours >= p_perfect - 0.5, (p_ours, p_perfect)
        assert ours.coverage[0][inner].min() > 0.99


def test_basis_pose_reproduces_its_view(plane):
    scene, _, mpis = plane
    for i in (0, 4, 8):
        out = render_views(mpis, K, scene.views[i].cam_from_world, W, H)
        truth = scene.load_image(i)
        assert psnr(out.rgb[0], truth) > 38.0
        assert ssim(out.rgb[0], truth) > 0.98
        assert out.mpi_indices[0, 0] == i  # its own MPI first


def test_coverage_is_zero_where_no_mpi_sees(plane):
    _, _, mpis = plane
    away = translation_pose(0.0, 0.0, 0.0, yaw_deg=180.0)  # looks away from every MPI
    side = translation_pose(3.0, 0.0)  # the right part of the image is outside every frustum
    out = render_views(mpis, np.stack([K, K]), np.stack([away, side]), W, H)
    assert out.coverage[0].max() == 0.0 and out.rgb[0].max() == 0
    assert out.coverage[1][:, -20:].max() == 0.0
    assert out.rgb[1][:, -20:].min() > 0  # holes are filled from the covered colours; coverage says where
    assert out.coverage[1][:, :20].min() > 0.99
    assert out.coverage.dtype == np.float32 and 0.0 <= out.coverage.min() and out.coverage.max() <= 1.0


def test_batched_low_resolution_rendering_matches_single_calls(plane):
    scene, _, mpis = plane
    Ks = np.array(K)
    Ks[:2] *= 0.5  # half-size rendering uses the downsampled MPI level
    poses = np.stack([translation_pose(0.03 * i, -0.02 * i, 0.02 * i) for i in range(5)])
    batch = render_views(mpis, Ks, poses, W // 2, H // 2)
    assert batch.rgb.shape == (5, H // 2, W // 2, 3) and batch.coverage.shape == (5, H // 2, W // 2)
    one = render_views(mpis, Ks, poses[3], W // 2, H // 2)
    np.testing.assert_array_equal(one.rgb[0], batch.rgb[3])
    # and it still looks like the scene
    small_truth = render_views(mpis, Ks, scene.views[4].cam_from_world, W // 2, H // 2).rgb[0]
    import cv2

    assert psnr(small_truth, cv2.resize(scene.load_image(4), (W // 2, H // 2), interpolation=cv2.INTER_AREA)) > 32


def test_lead_synthetic_scene_basis_pose(tmp_path):
    from server.pipeline.synthetic import make_scene

    scene = make_scene(tmp_path / "syn", seed=0, n_views=12, width=128, height=96)
    mpis = build_mpis(scene, planes=16, use_cache=False)
    for i in (0, 5):
        out = render_views(mpis, scene.views[i].camera.K, scene.views[i].cam_from_world, 128, 96)
        assert psnr(out.rgb[0], scene.load_image(i)) > 36.0


def test_torch_path_matches_opencv_path(plane, monkeypatch):
    """The accelerator code (torch grid_sample build and batched render), run on the CPU, agrees with OpenCV's."""
    scene, world, mpis = plane
    monkeypatch.setenv("VANTAGE_WARP", "torch")
    mpis_t = build_mpis(scene, planes=PLANES, neighbors=4, use_cache=False)
    diff = np.abs(np.asarray(mpis_t.rgba[4], float) - np.asarray(mpis.rgba[4], float))
    assert diff[..., 3].mean() < 2.0 and diff[..., :3].mean() < 3.0
    poses = np.stack([translation_pose(0.05, 0.04, 0.1), translation_pose(-0.1, 0.0, 0.0)])
    out_t = render_views(mpis_t, K, poses, W, H, batch_size=1)
    monkeypatch.delenv("VANTAGE_WARP")
    out_c = render_views(mpis, K, poses, W, H)
    inner = np.s_[:, 6:-6, 6:-6]
    assert np.abs(out_t.rgb[inner].astype(float) - out_c.rgb[inner]).mean() < 1.0
    truth, _ = world.render(K, poses[0], W, H)
    assert psnr(out_t.rgb[0], truth) > 40


def test_robust_blend_on_both_paths(plane, monkeypatch):
    """The robust blend (an option of the renderer) keeps an exact plane exact, and the accelerator code agrees."""
    scene, world, mpis = plane
    poses = np.stack([translation_pose(0.05, 0.04, 0.1), translation_pose(-0.1, 0.0, 0.0)])
    out_c = render_views(mpis, K, poses, W, H, robust_sigma=20.0)
    monkeypatch.setenv("VANTAGE_WARP", "torch")
    out_t = render_views(mpis, K, poses, W, H, batch_size=1, robust_sigma=20.0)
    inner = np.s_[:, 6:-6, 6:-6]
    assert np.abs(out_t.rgb[inner].astype(float) - out_c.rgb[inner]).mean() < 1.0
    truth, _ = world.render(K, poses[0], W, H)
    assert psnr(out_c.rgb[0], truth) > 40
