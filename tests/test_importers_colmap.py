"""COLMAP sparse model import (binary and text, through pycolmap) and the COLMAP text round trip."""

import numpy as np
import pycolmap
import pytest

from capture_builders import COLMAP_CAMERAS, write_colmap_project, write_png
from server.errors import SceneError
from server.pipeline.exporters.colmap_text import write_colmap_text
from server.pipeline.importers.colmap import read_colmap, read_points3D, read_points3D_binary
from server.pipeline.scene import read_scene, write_scene


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_import(tmp_path, binary):
    model, rec, cams = write_colmap_project(tmp_path, binary=binary)
    for path in (model, tmp_path / "sparse", tmp_path):  # the model, sparse/ or the project
        scene = read_colmap(path)
        assert scene.source == "colmap" and scene.units == "up-to-scale"
        assert [v.name for v in scene.views] == [f"images/img{i:03d}.png" for i in range(6)]
        assert scene.unregistered == []
        assert scene.root.resolve() == tmp_path.resolve()
    for i, view in enumerate(scene.views):
        assert np.abs(view.cam_from_world - cams[i]).max() < 1e-12
        model_name, params = COLMAP_CAMERAS[i % 3]
        K = view.camera.K
        if model_name == "SIMPLE_RADIAL":
            assert K[0, 0] == K[1, 1] == params[0] and view.camera.distortion == {
                "model": "SIMPLE_RADIAL",
                "params": [0.01],
            }
        elif model_name == "OPENCV":
            assert [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] == params[:4]
            assert view.camera.distortion == {"model": "OPENCV", "params": params[4:]}
        else:
            assert view.camera.distortion is None and [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] == params
        # bounds from the points it observes: all of them lie at depth 3..6 from near the origin
        assert 2.0 < view.bounds.near < view.bounds.far < 7.0
    assert scene.points_world.shape == (150, 3)
    assert scene.bounds.near == min(v.bounds.near for v in scene.views)


def test_colmap_text_round_trip(tmp_path):
    """COLMAP text -> scene -> COLMAP text keeps cameras (models and parameters), names, poses and points."""
    model, rec, _ = write_colmap_project(tmp_path / "proj", binary=False)
    scene = read_colmap(model)
    root = write_colmap_text(scene, tmp_path / "out")
    assert root.resolve() == (tmp_path / "proj" / "images").resolve()
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        assert (tmp_path / "out" / name).is_file()
    back = pycolmap.Reconstruction(str(tmp_path / "out"))
    original = {im.name: im for im in rec.images.values()}
    assert sorted(im.name for im in back.images.values()) == sorted(original)
    for im in back.images.values():
        src = original[im.name]
        c0, c1 = rec.cameras[src.camera_id], back.cameras[im.camera_id]
        assert c1.model.name == c0.model.name and (c1.width, c1.height) == (c0.width, c0.height)
        assert np.allclose(c1.params, c0.params, rtol=0, atol=1e-12)
        assert np.abs(im.cam_from_world().matrix() - src.cam_from_world().matrix()).max() < 1e-12
    assert back.num_cameras() == 3  # identical cameras are shared
    xyz0 = np.array(sorted(p.xyz.tolist() for p in rec.points3D.values()))
    xyz1 = np.array(sorted(p.xyz.tolist() for p in back.points3D.values()))
    assert np.abs(xyz0 - xyz1).max() < 1e-12
    # and the re-imported scene equals the first one
    again = read_colmap(tmp_path / "out", images_dir=root)
    for a, b in zip(scene.views, again.views):
        assert a.name == b.name and np.abs(a.cam_from_world - b.cam_from_world).max() < 1e-12
        assert np.array_equal(a.camera.K, b.camera.K) and a.camera.distortion == b.camera.distortion


def test_colmap_scene_json_round_trip_keeps_distortion(tmp_path):
    model, _, _ = write_colmap_project(tmp_path / "proj")
    scene = read_colmap(model)
    write_scene(scene, tmp_path / "scene")
    back = read_scene(tmp_path / "scene")
    assert [v.camera.distortion for v in back.views] == [v.camera.distortion for v in scene.views]
    assert np.array_equal(back.points_world, scene.points_world)


def test_colmap_images_smaller_than_cameras_are_scaled(tmp_path):
    model, _, _ = write_colmap_project(tmp_path, size=(64, 48))
    for i in range(6):
        write_png(tmp_path / "images_2" / f"img{i:03d}.png", 32, 24)
    scene = read_colmap(model, images_dir="images_2")
    assert scene.views[0].name == "images_2/img000.png"
    assert scene.views[0].camera.K[0, 0] == pytest.approx(30.0) and scene.views[0].camera.width == 32


def test_colmap_errors(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        read_colmap(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneError, match="no COLMAP model"):
        read_colmap(tmp_path / "empty")
    model, _, _ = write_colmap_project(tmp_path / "p")
    (model / "images.bin").unlink()
    with pytest.raises(SceneError, match="not a complete COLMAP model.*no images"):
        read_colmap(model)
    model, _, _ = write_colmap_project(tmp_path / "q")
    (model / "cameras.bin").write_bytes(b"\x01\x02garbage")
    with pytest.raises(SceneError, match="pycolmap cannot read"):
        read_colmap(model)
    model, _, _ = write_colmap_project(tmp_path / "r")
    (tmp_path / "r" / "images" / "img003.png").unlink()
    with pytest.raises(SceneError, match="img003.png.* is not in"):
        read_colmap(model)
    model, _, _ = write_colmap_project(tmp_path / "s")
    import shutil

    shutil.rmtree(tmp_path / "s" / "images")
    with pytest.raises(SceneError, match="give their folder with --images"):
        read_colmap(model)
    assert len(read_colmap(model, check_images=False).views) == 6
    with pytest.raises(SceneError, match="does not exist"):
        read_colmap(model, images_dir="nowhere")


def test_points3D_readers_agree(tmp_path):
    model, rec, _ = write_colmap_project(tmp_path / "b", binary=True)
    model_t, _, _ = write_colmap_project(tmp_path / "t", binary=False)
    xyz_b = read_points3D_binary(model / "points3D.bin")
    xyz_t = read_points3D(model_t / "points3D.txt")
    expected = np.array([rec.points3D[i].xyz for i in sorted(rec.points3D)])
    assert np.array_equal(xyz_b, expected) and np.allclose(xyz_t, expected, atol=1e-12)
    (tmp_path / "bad.bin").write_bytes((model / "points3D.bin").read_bytes()[:-3])
    with pytest.raises(SceneError, match="truncated|not a COLMAP"):
        read_points3D_binary(tmp_path / "bad.bin")


def test_flower_sparse_model_is_incomplete_but_its_points_are_read(flower_dir):
    with pytest.raises(SceneError, match="no images.bin.*--format llff"):
        read_colmap(flower_dir / "sparse" / "0")
    points = read_points3D_binary(flower_dir / "sparse" / "0" / "points3D.bin")
    assert points.shape[1] == 3 and len(points) > 1000 and np.all(np.isfinite(points))
