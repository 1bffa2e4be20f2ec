"""nerfstudio / instant-ngp transforms.json import: OpenGL camera-to-world, intrinsics, overrides, distortion kept."""

import json
import math

import numpy as np
import pytest

from capture_builders import write_png, write_transforms_capture
from server.errors import SceneError
from server.pipeline.geometry import project
from server.pipeline.importers.transforms import read_transforms
from server.pipeline.scene import read_scene, write_scene


def test_transforms_import_poses_and_intrinsics(tmp_path):
    doc, cams = write_transforms_capture(tmp_path, k1=0.01, k2=-0.002, p1=0.0005, p2=-0.0001)
    scene = read_transforms(tmp_path / "transforms.json")
    assert scene.source == "transforms" and scene.bounds is None
    assert [v.name for v in scene.views] == [f"images/frame_{i:05d}.png" for i in range(4)]
    for view, true in zip(scene.views, cams):
        assert np.abs(view.cam_from_world - true).max() < 1e-12
        assert view.camera.K.tolist() == [[35.0, 0, 20.5], [0, 36.0, 14.5], [0, 0, 1]]
        assert view.camera.distortion == {"model": "OPENCV", "params": [0.01, -0.002, 0.0005, -0.0001]}
        # the subject is in front of every camera (OpenGL -z forward became OpenCV +z)
        _, z = project(view.camera.K, view.cam_from_world, np.array([[0.0, 0.0, 4.0]]))
        assert z[0] > 3.5
    # the distortion survives scene.json
    write_scene(scene, tmp_path / "scene")
    assert read_scene(tmp_path / "scene").views[2].camera.distortion["params"] == [0.01, -0.002, 0.0005, -0.0001]


def test_transforms_per_frame_overrides_and_fov_fallback(tmp_path):
    doc, _ = write_transforms_capture(tmp_path)
    for key in ("fl_x", "fl_y", "cx", "cy"):
        del doc[key]
    doc["camera_angle_x"] = 2 * math.atan(20 / 25.0)  # fx = 0.5 * 40 / tan(angle / 2) = 25
    doc["frames"][1].update(fl_x=50.0, fl_y=51.0, cx=19.0, k1=0.1)
    doc["frames"][2]["file_path"] = "images/frame_00002"  # NeRF-synthetic style, no extension
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    scene = read_transforms(tmp_path)
    assert scene.views[0].camera.K[0, 0] == pytest.approx(25.0) and scene.views[0].camera.K[1, 1] == pytest.approx(25.0)
    assert scene.views[0].camera.K[:2, 2].tolist() == [20.0, 15.0] and scene.views[0].camera.distortion is None
    assert scene.views[1].camera.K.tolist() == [[50.0, 0, 19.0], [0, 51.0, 15.0], [0, 0, 1]]
    assert scene.views[1].camera.distortion == {"model": "OPENCV", "params": [0.1, 0.0, 0.0, 0.0]}
    assert scene.views[2].name == "images/frame_00002.png"


def test_transforms_fisheye_and_scaled_images(tmp_path):
    write_transforms_capture(
        tmp_path,
        size=(40, 30),
        camera_model="OPENCV_FISHEYE",
        k1=0.1,
        k2=0.01,
        k3=0.001,
        k4=0.0001,
        w=80,
        h=60,
        fl_x=70.0,
        fl_y=70.0,
        cx=40.0,
        cy=30.0,
    )  # images at half the stored size
    scene = read_transforms(tmp_path)
    assert scene.views[0].camera.distortion == {"model": "OPENCV_FISHEYE", "params": [0.1, 0.01, 0.001, 0.0001]}
    assert scene.views[0].camera.K[0, 0] == 35.0 and scene.views[0].camera.width == 40


def test_transforms_errors(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        read_transforms(tmp_path / "transforms.json")
    (tmp_path / "transforms.json").write_text('{"frames": [ {"file_path": "a.png", ')
    with pytest.raises(SceneError, match="not valid JSON"):
        read_transforms(tmp_path)
    (tmp_path / "transforms.json").write_text('{"fl_x": 30}')
    with pytest.raises(SceneError, match="'frames' must be a non-empty list"):
        read_transforms(tmp_path)
    doc, _ = write_transforms_capture(tmp_path / "a")
    (tmp_path / "a" / "images" / "frame_00001.png").unlink()
    with pytest.raises(SceneError, match="transforms.json: frame .images/frame_00001.png.: image file not found"):
        read_transforms(tmp_path / "a")
    doc, _ = write_transforms_capture(tmp_path / "b")
    doc["frames"][0]["transform_matrix"][0][0] = float("nan")
    (tmp_path / "b" / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(SceneError, match="frame_00000.png.*transform_matrix contains a non-finite"):
        read_transforms(tmp_path / "b")
    doc["frames"][0]["transform_matrix"] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1.1, 0], [0, 0, 0, 1]]
    (tmp_path / "b" / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(SceneError, match="frame_00000.png.*not orthonormal"):
        read_transforms(tmp_path / "b")
    doc, _ = write_transforms_capture(tmp_path / "c")
    del doc["fl_x"], doc["fl_y"]
    (tmp_path / "c" / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(SceneError, match="no focal length"):
        read_transforms(tmp_path / "c")
    write_transforms_capture(tmp_path / "d")
    write_png(tmp_path / "d" / "other" / "x.png", 40, 30)
    with pytest.raises(SceneError, match="4 frames but .* holds 1 images"):
        read_transforms(tmp_path / "d", images_dir="other")
    (tmp_path / "d" / "none").mkdir()
    with pytest.raises(SceneError, match="holds no images"):
        read_transforms(tmp_path / "d", images_dir="none")
