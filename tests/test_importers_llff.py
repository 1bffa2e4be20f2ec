"""LLFF poses_bounds.npy import (exact axis conversion, intrinsics scaling, bounds) and LLFF -> scene -> LLFF round
trip."""

import numpy as np
import pytest

from capture_builders import write_llff_capture
from server.errors import SceneError
from server.pipeline.exporters.llff import write_llff
from server.pipeline.geometry import camera_center, project
from server.pipeline.importers.llff import read_llff, world_from_cam_cv


def test_llff_axes_convert_exactly():
    # LLFF camera-to-world with identity rotation: camera down = world x, right = world y, back = world z
    m = np.concatenate([np.eye(3), [[1.0], [2.0], [3.0]]], axis=1)
    cv = world_from_cam_cv(m)
    assert np.array_equal(cv[:, 0], [0, 1, 0])  # right
    assert np.array_equal(cv[:, 1], [1, 0, 0])  # down
    assert np.array_equal(cv[:, 2], [0, 0, -1])  # forward = -back
    assert np.array_equal(cv[:, 3], [1, 2, 3])
    assert np.isclose(np.linalg.det(cv[:, :3]), 1.0)


def test_llff_import_poses_intrinsics_bounds(tmp_path):
    data, cams = write_llff_capture(tmp_path, n=6, full=(160, 120), factors=(1, 4), focal=150.0)
    scene = read_llff(tmp_path, images="images_4")
    assert scene.source == "llff" and scene.units == "up-to-scale"
    assert [v.name for v in scene.views] == [f"images_4/img{i:03d}.png" for i in range(6)]
    for view, true, row in zip(scene.views, cams, data):
        assert (view.camera.width, view.camera.height) == (40, 30)
        assert view.camera.K[0, 0] == pytest.approx(150.0 / 4, rel=1e-12)
        assert view.camera.K[1, 1] == pytest.approx(150.0 / 4, rel=1e-12)
        assert view.camera.K[:2, 2] == pytest.approx([20.0, 15.0])
        assert np.abs(view.cam_from_world - true).max() < 1e-12
        assert view.bounds.near == row[15] and view.bounds.far == row[16]
        # the LLFF translation column is the camera centre
        assert np.allclose(camera_center(view.cam_from_world), row[:15].reshape(3, 5)[:, 3], atol=1e-12)
    assert scene.bounds.near == data[:, 15].min() and scene.bounds.far == data[:, 16].max()
    # a point on the subject projects inside every image, in front of the camera
    for view in scene.views:
        uv, z = project(view.camera.K, view.cam_from_world, np.array([[0.0, 0.0, 4.0]]))
        assert z[0] > 0 and 0 < uv[0, 0] < 40 and 0 < uv[0, 1] < 30


def test_llff_default_folder_is_full_resolution(tmp_path):
    write_llff_capture(tmp_path, n=3, factors=(1, 4))
    scene = read_llff(tmp_path)
    assert scene.views[0].name == "images/img000.png" and scene.views[0].camera.K[0, 0] == 150.0


@pytest.mark.parametrize("images", ["images", "images_4"])
def test_llff_scene_llff_round_trip_is_identical(tmp_path, images):
    data, _ = write_llff_capture(tmp_path / "cap", n=6, factors=(1, 4))
    scene = read_llff(tmp_path / "cap", images=images)
    out = write_llff(scene, tmp_path / "out")
    again = np.load(out)
    assert again.shape == data.shape
    assert np.abs(again - data).max() < 1e-9


def test_llff_round_trip_through_scene_json(tmp_path):
    from server.pipeline.scene import read_scene, write_scene

    data, _ = write_llff_capture(tmp_path / "cap", n=4, factors=(1, 4))
    write_scene(read_llff(tmp_path / "cap", images="images_4"), tmp_path / "scene")
    scene = read_scene(tmp_path / "scene")
    assert scene.image_path(0).resolve() == (tmp_path / "cap" / "images_4" / "img000.png").resolve()
    assert np.abs(np.load(write_llff(scene, tmp_path / "x.npy")) - data).max() < 1e-9


def test_llff_errors(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        read_llff(tmp_path / "nothing")
    (tmp_path / "a").mkdir()
    with pytest.raises(SceneError, match="poses_bounds.npy does not exist"):
        read_llff(tmp_path / "a")
    (tmp_path / "a" / "poses_bounds.npy").write_bytes(b"not numpy at all")
    with pytest.raises(SceneError, match="not a readable .npy"):
        read_llff(tmp_path / "a")
    np.save(tmp_path / "a" / "poses_bounds.npy", np.zeros((3, 15)))
    with pytest.raises(SceneError, match="N x 17"):
        read_llff(tmp_path / "a")
    write_llff_capture(tmp_path / "b", n=4, factors=(4,))
    (tmp_path / "b" / "images_4" / "img003.png").unlink()
    with pytest.raises(SceneError, match="4 poses but .* holds 3 images"):
        read_llff(tmp_path / "b", images="images_4")
    (tmp_path / "b" / "empty").mkdir()
    with pytest.raises(SceneError, match="holds no images"):
        read_llff(tmp_path / "b", images="empty")
    with pytest.raises(SceneError, match="does not exist"):
        read_llff(tmp_path / "b", images="images_2")
    write_llff_capture(tmp_path / "c", n=3, factors=(4,))
    data = np.load(tmp_path / "c" / "poses_bounds.npy")
    data[1, 3] = np.nan
    np.save(tmp_path / "c" / "poses_bounds.npy", data)
    with pytest.raises(SceneError, match="row 1 .*non-finite"):
        read_llff(tmp_path / "c", images="images_4")


def test_llff_wrong_aspect_folder_is_refused(tmp_path):
    from capture_builders import write_png

    write_llff_capture(tmp_path, n=2, factors=(4,))
    for i in range(2):
        write_png(tmp_path / "sq" / f"img{i:03d}.png", 30, 30)
    with pytest.raises(SceneError, match="different aspect ratio"):
        read_llff(tmp_path, images="sq")


def test_flower_llff_import(flower_dir):
    scene = read_llff(flower_dir, images="images_8")
    assert len(scene.views) == 34
    assert scene.views[0].name == "images_8/image000.png"
    for view in scene.views:
        assert (view.camera.width, view.camera.height) == (504, 378)
        assert view.camera.K[0, 0] == pytest.approx(3575.06 / 8, rel=1e-6)
        assert view.camera.K[1, 1] == pytest.approx(3575.06 / 8, rel=1e-6)
    raw = np.load(flower_dir / "poses_bounds.npy")
    assert np.allclose(scene.centers, raw[:, :15].reshape(-1, 3, 5)[:, :, 3], atol=1e-9)
    assert scene.bounds.near == pytest.approx(raw[:, 15].min()) and scene.bounds.far == pytest.approx(raw[:, 16].max())


def test_flower_points_lie_in_front_of_every_camera(flower_dir):
    """The COLMAP points (same world as poses_bounds.npy) are at z > 0 in every camera, within the LLFF bounds."""
    scene = read_llff(flower_dir, images="images_8")
    assert scene.points_world is not None and len(scene.points_world) > 1000
    for view in scene.views:
        z = scene.points_world @ view.cam_from_world[2, :3] + view.cam_from_world[2, 3]
        assert np.all(z > 0)
        assert np.percentile(z, 50) > view.bounds.near and np.percentile(z, 50) < view.bounds.far
