"""Working resolution and streamed MPIs: built at the job's resolution from photos resized once, read back within a
byte budget, rendering exactly what the unbounded set renders."""

import numpy as np
import pytest

from server.errors import VantageError
from server.pipeline.budget import ByteLRU, MemoryBudget
from server.pipeline.image_metrics import psnr
from server.pipeline.mpi import MPIPlanes, build_mpis, cost_factor, mpi_bytes, working_max_side, working_size
from server.pipeline.render import mpi_order, render_views
from tests.mpi_scenes import H, K, PLANES, W, plane_scene, translation_pose


def test_working_resolution_rule():
    assert working_max_side(1920, 455) == 640  # a phone frame, candidates at 256 x 455
    assert working_max_side(504, 256) == 0  # LLFF images_8 already fit: their own resolution
    assert working_max_side(4000, 1000) == 1250  # a big rendering raises it (1.25 x its long side)
    assert working_max_side(1920, 455, mpi_size=0) == 0 and working_max_side(1920, 455, mpi_size=800) == 800
    with pytest.raises(VantageError):
        working_max_side(1920, 455, mpi_size=-1)
    assert working_size(1080, 1920, 640) == (360, 640) and working_size(504, 378, 640) == (504, 378)
    assert working_size(504, 378, 0) == (504, 378)
    # the plane sweep keeps the old 4:3 resolutions and a fixed pixel count for other shapes
    assert cost_factor(504, 378, 256) == 2 and cost_factor(384, 288, 256) == 2 and cost_factor(1008, 756, 256) == 4
    assert cost_factor(360, 640, 256) == 2


def test_mpis_at_working_resolution_render_the_full_size_view(tmp_path):
    scene, world = plane_scene(tmp_path / "scene")
    full = build_mpis(scene, planes=PLANES, use_cache=False)
    small = build_mpis(scene, planes=PLANES, use_cache=False, max_side=64)
    assert small.size(0) == working_size(W, H, 64) == (64, 48)
    np.testing.assert_allclose(small.K[0][:2], K[:2] * (64 / W), rtol=1e-12)  # K scaled with the photos
    assert small.params["max_side"] == 64 and full.params["max_side"] == 0
    pose = translation_pose(0.05, 0.04, 0.1)
    truth, _ = world.render(K, pose, W, H)
    inner = np.s_[6:-6, 6:-6]
    p_full = psnr(render_views(full, K, pose, W, H).rgb[0][inner], truth[inner])
    p_small = psnr(render_views(small, K, pose, W, H).rgb[0][inner], truth[inner])
    assert p_full > 25.0  # the comparison means something
    assert p_small > 20.0 and p_small < p_full + 0.5, (p_small, p_full)
    # photos given already loaded (at full size) build the same MPIs as photos read from disk
    given = build_mpis(scene, planes=PLANES, use_cache=False, max_side=64, images=scene.load_images())
    np.testing.assert_array_equal(np.asarray(given.rgba[3]), np.asarray(small.rgba[3]))


def test_cached_mpis_stream_within_the_byte_budget(tmp_path):
    scene, _ = plane_scene(tmp_path / "scene")
    built = build_mpis(scene, planes=PLANES, cache_dir=tmp_path / "cache")
    poses = np.stack([translation_pose(x, y) for x in (-0.3, 0.0, 0.3) for y in (-0.2, 0.2)])
    unbounded = build_mpis(scene, planes=PLANES, use_cache=False)
    expected = render_views(unbounded, K, poses, 48, 36)

    streamed = build_mpis(scene, planes=PLANES, cache_dir=tmp_path / "cache")
    assert streamed.from_cache and streamed.key == built.key and isinstance(streamed.rgba, MPIPlanes)
    one = mpi_bytes(W, H, PLANES)
    assert streamed.nbytes(0) == one and streamed.size(4) == (W, H)
    streamed.set_memory_budget(3 * one)  # fewer than the 9 MPIs, at least the renderer's 2 + 1
    out = render_views(streamed, K, poses, 48, 36, num_mpis=2)
    ref = render_views(unbounded, K, poses, 48, 36, num_mpis=2)
    np.testing.assert_array_equal(out.rgb, ref.rgb)
    np.testing.assert_array_equal(out.coverage, ref.coverage)
    stats = streamed.memory_stats()
    assert stats["peak_mb"] * 2**20 <= 3 * one + 1 and stats["misses"] >= 1
    assert streamed.rgba.memory.bytes <= 3 * one
    assert expected.rgb.shape == (len(poses), 36, 48, 3)


def test_render_order_groups_poses_that_share_mpis():
    idx = np.array([[3, 1], [0, 2], [1, 3], [2, 0], [5, 4]])
    order = mpi_order(idx)
    assert sorted(order.tolist()) == list(range(5))
    keys = [tuple(sorted(idx[i])) for i in order]
    assert keys == sorted(keys)  # poses blending the same MPIs are next to each other
    assert keys[:4] == [(0, 2), (0, 2), (1, 3), (1, 3)]


def test_byte_lru_evicts_least_recently_used_and_skips_oversized():
    lru = ByteLRU(300)
    a, b, c = (np.zeros(100, np.uint8) for _ in range(3))
    lru["a"], lru["b"], lru["c"] = a, b, c
    assert lru.get("a") is a  # a is now the most recent
    lru["d"] = np.zeros(100, np.uint8)
    assert "b" not in lru and "a" in lru and lru.bytes == 300
    lru["huge"] = np.zeros(1000, np.uint8)  # bigger than the budget: not kept, nothing evicted for it
    assert "huge" not in lru and len(lru) == 3
    lru["pair"] = (np.zeros(50, np.uint8), np.zeros(50, np.uint8))
    assert lru.bytes <= 300 and lru.peak_bytes <= 300


def test_memory_budget():
    budget = MemoryBudget.from_gb(8)
    assert budget.gb == 8
    assert budget.mpi_cache_bytes(30 * 2**20, 4) == 2**30  # capped at 1 GiB
    assert MemoryBudget.from_gb(1).mpi_cache_bytes(400 * 2**20, 4) == 5 * 400 * 2**20  # one rendering's + 1
    assert MemoryBudget.from_gb(None, workers=4).total_bytes * 4 == pytest.approx(
        MemoryBudget.from_gb(None).total_bytes, rel=1e-6
    )
    for bad in (0.1, float("nan"), -3):
        with pytest.raises(VantageError):
            MemoryBudget.from_gb(bad)


def test_accelerator_path_streams_alike(tmp_path, monkeypatch):
    """The torch (accelerator) path, forced on the CPU: batches in MPI order, a bounded device cache, same pixels."""
    monkeypatch.setenv("VANTAGE_WARP", "torch")
    scene, _ = plane_scene(tmp_path / "scene")
    build_mpis(scene, planes=PLANES, cache_dir=tmp_path / "cache")
    streamed = build_mpis(scene, planes=PLANES, cache_dir=tmp_path / "cache")
    streamed.set_memory_budget(3 * streamed.nbytes(0))
    unbounded = build_mpis(scene, planes=PLANES, use_cache=False)
    poses = np.stack([translation_pose(x, y) for x in (0.3, -0.3, 0.0) for y in (0.2, -0.2)])
    out = render_views(streamed, K, poses, 48, 36, num_mpis=2, batch_size=2)
    ref = render_views(unbounded, K, poses, 48, 36, num_mpis=2, batch_size=6)
    np.testing.assert_allclose(out.rgb.astype(int), ref.rgb.astype(int), atol=1)
    np.testing.assert_allclose(out.coverage, ref.coverage, atol=1e-5)


def test_levels_do_not_push_full_size_mpis_into_memory(tmp_path):
    """Renderings smaller than the MPIs use a downsampled level; computing it must not keep the full-size MPI, so
    a budget that holds every level but not every MPI never recomputes a level."""
    scene, _ = plane_scene(tmp_path / "scene")
    build_mpis(scene, planes=PLANES, cache_dir=tmp_path / "cache")
    streamed = build_mpis(scene, planes=PLANES, cache_dir=tmp_path / "cache")
    level_bytes = mpi_bytes(W // 2, H // 2, PLANES)
    streamed.set_memory_budget(int(9.5 * level_bytes))  # all 9 levels (and their K); full-size MPIs are 4x bigger
    poses = np.stack([translation_pose(x, y) for x in (-0.3, 0.0, 0.3) for y in (-0.2, 0.2)])
    for _ in range(3):
        render_views(streamed, K, poses, W // 2, H // 2)
    memory = streamed.rgba.memory
    assert memory.misses <= 2 * 9  # each level computed once (a level miss and a source miss), whatever the passes
    assert all(key[0] != "planes" for key in memory._items)
