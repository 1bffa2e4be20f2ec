"""The MPI cache: reused while nothing changes, rebuilt when a pose, an image or a parameter changes."""

import json

import cv2
import numpy as np

from server.pipeline.mpi import CACHE_DIRNAME, build_mpis, load_mpis, scene_key, MPIParams
from server.pipeline.scene import read_scene
from tests.mpi_scenes import plane_scene


def test_cache_reused_and_invalidated(tmp_path):
    scene, _ = plane_scene(tmp_path / "scene")
    cache = tmp_path / "cache"
    first = build_mpis(scene, planes=6, neighbors=2, cache_dir=cache)
    assert not first.from_cache and first.cache_path is not None and (first.cache_path / "meta.json").is_file()
    again = build_mpis(read_scene(tmp_path / "scene"), planes=6, neighbors=2, cache_dir=cache)
    assert again.from_cache and again.key == first.key
    for a, b in zip(first.rgba, again.rgba):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    moved = read_scene(tmp_path / "scene")
    moved.views[3].cam_from_world = moved.views[3].cam_from_world.copy()
    moved.views[3].cam_from_world[0, 3] += 0.01  # one pose moves by 1 cm
    rebuilt = build_mpis(moved, planes=6, neighbors=2, cache_dir=cache)
    assert not rebuilt.from_cache and rebuilt.key != first.key
    assert load_mpis(first.cache_path, rebuilt.key) is None

    assert not build_mpis(scene, planes=7, neighbors=2, cache_dir=cache).from_cache  # a parameter changes


def test_cache_invalidated_when_an_image_changes_and_default_location(tmp_path):
    scene, _ = plane_scene(tmp_path / "scene")
    built = build_mpis(scene, planes=6, neighbors=2)
    assert built.cache_path.parent == tmp_path / "scene" / CACHE_DIRNAME
    key = scene_key(scene, MPIParams(planes=6, neighbors=2))
    assert key == built.key
    img = cv2.imread(str(scene.image_path(0)))
    img[:5, :5] = 0
    cv2.imwrite(str(scene.image_path(0)), img)
    assert scene_key(scene, MPIParams(planes=6, neighbors=2)) != key
    assert not build_mpis(scene, planes=6, neighbors=2).from_cache
    meta = json.loads((built.cache_path.parent.glob("mpi-*").__next__() / "meta.json").read_text())
    assert meta["format"] == "vantage.mpi/1"
