"""Exporters: LLFF and COLMAP text, what they keep, what they warn about, and the flower COLMAP-vs-LLFF check."""

import warnings

import numpy as np
import pycolmap
import pytest

from capture_builders import write_llff_capture, write_transforms_capture
from server.errors import SceneError
from server.pipeline.exporters.colmap_text import write_colmap_text
from server.pipeline.exporters.llff import LossyExportWarning, poses_bounds_array, write_llff
from server.pipeline.importers import import_capture
from server.pipeline.importers.colmap import read_colmap
from server.pipeline.importers.llff import read_llff
from server.pipeline.importers.transforms import read_transforms


def test_colmap_export_keeps_transforms_distortion(tmp_path):
    write_transforms_capture(tmp_path / "cap", k1=0.01, k2=-0.002, p1=0.0005, p2=-0.0001)
    scene = read_transforms(tmp_path / "cap")
    write_colmap_text(scene, tmp_path / "model")
    rec = pycolmap.Reconstruction(str(tmp_path / "model"))
    cam = next(iter(rec.cameras.values()))
    assert rec.num_cameras() == 1 and cam.model.name == "OPENCV"
    assert np.allclose(cam.params, [35.0, 36.0, 20.5, 14.5, 0.01, -0.002, 0.0005, -0.0001], atol=1e-15)
    back = read_colmap(tmp_path / "model", images_dir=tmp_path / "cap" / "images")
    for a, b in zip(scene.views, back.views):
        assert np.abs(a.cam_from_world - b.cam_from_world).max() < 1e-12
        assert a.camera.distortion == b.camera.distortion


def test_llff_export_warns_about_what_it_cannot_hold(tmp_path):
    write_transforms_capture(tmp_path / "cap", k1=0.01)  # fx != fy, off-centre principal point, distortion
    scene = read_transforms(tmp_path / "cap")
    with pytest.raises(SceneError, match="no depth bounds"):
        poses_bounds_array(scene)
    scene.points_world = np.random.default_rng(0).uniform([-1, -1, 3], [1, 1, 6], (100, 3))
    with pytest.warns(LossyExportWarning, match="fx != fy"):
        data = np.load(write_llff(scene, tmp_path / "pb.npy"))
    assert data.shape == (4, 17) and np.all(data[:, 15] > 2) and np.all(data[:, 16] < 7)
    assert np.all(data[:, 14] == 35.0) and np.all(data[:, 4] == 30) and np.all(data[:, 9] == 40)


def test_llff_export_is_silent_when_lossless(tmp_path):
    write_llff_capture(tmp_path / "cap", n=3, factors=(4,))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_llff(read_llff(tmp_path / "cap", images="images_4"), tmp_path / "out")


def test_llff_export_sorts_views_by_name(tmp_path):
    data, _ = write_llff_capture(tmp_path / "cap", n=4, factors=(4,))
    scene = read_llff(tmp_path / "cap", images="images_4")
    scene.views.reverse()
    assert np.abs(np.load(write_llff(scene, tmp_path / "out")) - data).max() < 1e-9


def test_flower_colmap_and_llff_give_the_same_camera_centres(flower_dir, tmp_path):
    """The shared flower capture has no images.bin, so its own COLMAP model cannot be imported. The COLMAP path is
    checked instead by exporting the LLFF-imported flower as a COLMAP text model, importing that through pycolmap
    like any COLMAP model, and comparing camera centres (and intrinsics, and the re-exported LLFF file)."""
    llff = import_capture(flower_dir, images="images_8", out_dir=tmp_path / "llff_scene")
    image_root = write_colmap_text(llff, tmp_path / "flower_colmap" / "sparse" / "0")
    colmap = import_capture(
        tmp_path / "flower_colmap", format="colmap", images=str(image_root), out_dir=tmp_path / "colmap_scene"
    )
    assert colmap.source == "colmap" and len(colmap.views) == 34
    assert [v.name for v in colmap.views] == [v.name for v in llff.views]
    scale = np.abs(llff.centers - llff.centers.mean(0)).max()
    assert np.abs(colmap.centers - llff.centers).max() / scale < 1e-6
    for a, b in zip(llff.views, colmap.views):
        assert np.allclose(a.camera.K, b.camera.K, rtol=1e-12)
    # its depth bounds come from the exported points (LLFF-style percentiles) and agree roughly with LLFF's
    assert colmap.bounds.near == pytest.approx(llff.bounds.near, rel=0.2)
    raw = np.load(flower_dir / "poses_bounds.npy")
    assert np.abs(np.load(write_llff(llff, tmp_path / "pb.npy")) - raw).max() < 1e-9


def test_synthetic_scene_survives_both_exporters(tmp_path):
    """A metric synthetic scene -> COLMAP text -> scene and -> LLFF -> scene keeps poses, intrinsics and (LLFF)
    bounds."""
    from server.pipeline.scene import read_scene
    from server.pipeline.synthetic import make_scene

    make_scene(tmp_path / "syn", n_views=4, width=96, height=72, points=400)
    scene = read_scene(tmp_path / "syn")
    root = write_colmap_text(scene, tmp_path / "colmap")
    back = read_colmap(tmp_path / "colmap", images_dir=root)
    assert np.abs(back.centers - scene.centers).max() < 1e-12
    assert all(np.allclose(a.camera.K, b.camera.K, rtol=1e-14) for a, b in zip(scene.views, back.views))
    # bounds re-derived from the exported points bracket the true depth range loosely
    assert back.bounds.near >= scene.bounds.near * 0.9 and back.bounds.far <= scene.bounds.far * 1.1
    write_llff(scene, tmp_path / "llff")
    (tmp_path / "llff" / "images").symlink_to((tmp_path / "syn" / "images").resolve())
    again = read_llff(tmp_path / "llff")
    assert np.abs(again.centers - scene.centers).max() < 1e-12
    for a, b in zip(scene.views, again.views):
        assert np.allclose(a.camera.K, b.camera.K, rtol=1e-14)
        assert (a.bounds.near, a.bounds.far) == (b.bounds.near, b.bounds.far)
