"""scene.json validation: each bad input gives an error that names the image and the field."""

import json

import numpy as np
import pytest

from capture_builders import grid_cam_from_worlds, write_png
from server.errors import SceneError
from server.pipeline.geometry import look_at, project, world_to_camera
from server.pipeline.scene import ROTATION_TOL, read_scene


def _doc(tmp_path, n=2):
    cams = grid_cam_from_worlds(n)
    images = []
    for i, m in enumerate(cams):
        write_png(tmp_path / "images" / f"v{i}.png", 40, 30)
        images.append(
            {
                "name": f"images/v{i}.png",
                "width": 40,
                "height": 30,
                "K": [[30.0, 0, 20], [0, 30.0, 15], [0, 0, 1]],
                "cam_from_world": m.tolist(),
                "bounds": {"near": 2.0, "far": 8.0},
            }
        )
    return {
        "format": "vantage.scene/1",
        "units": "up-to-scale",
        "source": "synthetic",
        "bounds": {"near": 2.0, "far": 8.0},
        "images": images,
    }


def _write(tmp_path, doc):
    # allow_nan: json writes NaN / Infinity tokens, which Python's reader accepts
    (tmp_path / "scene.json").write_text(json.dumps(doc, allow_nan=True))
    return tmp_path


def test_valid_scene_reads(tmp_path):
    scene = read_scene(_write(tmp_path, _doc(tmp_path)))
    assert len(scene.views) == 2 and scene.bounds.far == 8.0


def test_missing_image_file(tmp_path):
    doc = _doc(tmp_path)
    (tmp_path / "images" / "v1.png").unlink()
    with pytest.raises(SceneError, match=r"image 'images/v1.png': name: file .* does not exist"):
        read_scene(_write(tmp_path, doc))


@pytest.mark.parametrize(
    "field,path,value",
    [
        ("cam_from_world", ("cam_from_world", 0, 3), float("nan")),
        ("K", ("K", 0, 0), float("inf")),
        ("width", ("width",), float("nan")),
        ("bounds", ("bounds", "far"), float("inf")),
    ],
)
def test_non_finite_number(tmp_path, field, path, value):
    doc = _doc(tmp_path)
    target = doc["images"][1]
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    with pytest.raises(SceneError, match=rf"image 'images/v1.png': {field}.*(non-finite|0 < near < far)") as err:
        read_scene(_write(tmp_path, doc))
    assert "\n" not in str(err.value)


def test_rotation_given_to_1e3_is_reorthonormalised(tmp_path):
    doc = _doc(tmp_path)
    m = np.array(doc["images"][0]["cam_from_world"])
    doc["images"][0]["cam_from_world"] = np.round(m, 4).tolist()  # off by up to 5e-5 per entry
    scene = read_scene(_write(tmp_path, doc))
    R = scene.views[0].cam_from_world[:, :3]
    assert np.abs(R @ R.T - np.eye(3)).max() < ROTATION_TOL
    assert abs(np.linalg.det(R) - 1) < ROTATION_TOL
    assert np.abs(R - m[:, :3]).max() < 1e-3


@pytest.mark.parametrize("scale", [1.01, -1.0])
def test_rotation_not_orthonormal(tmp_path, scale):
    doc = _doc(tmp_path)
    m = np.array(doc["images"][1]["cam_from_world"])
    m[0, :3] *= scale  # stretched, or a reflection (det -1)
    doc["images"][1]["cam_from_world"] = m.tolist()
    with pytest.raises(SceneError, match=r"image 'images/v1.png': cam_from_world rotation is not orthonormal"):
        read_scene(_write(tmp_path, doc))


def test_wrong_image_size(tmp_path):
    doc = _doc(tmp_path)
    doc["images"][0]["width"] = 41
    with pytest.raises(SceneError, match=r"image 'images/v0.png': width/height say 41x30 but the file is 40x30"):
        read_scene(_write(tmp_path, doc))


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda d: d["images"][0].pop("K"), r"image 'images/v0.png': field 'K' is missing"),
        (lambda d: d["images"][0].update(K=[[1, 0], [0, 1]]), r"image 'images/v0.png': K must be 3x3"),
        (
            lambda d: d["images"][0].update(distortion={"model": "OPENCV", "params": [float("nan"), 0, 0, 0]}),
            r"image 'images/v0.png': distortion: params must be finite",
        ),
        (lambda d: d["images"][0].update(ar_world_from_cam=["a"] * 16), r"image 'images/v0.png': ar_world_from_cam"),
        (lambda d: d.update(format="vantage.scene/9"), r"format must be 'vantage.scene/1'"),
        (lambda d: d.update(images=[]), r"'images' must be a non-empty list"),
    ],
)
def test_other_malformed_fields(tmp_path, mutate, match):
    doc = _doc(tmp_path)
    mutate(doc)
    with pytest.raises(SceneError, match=match):
        read_scene(_write(tmp_path, doc))


def test_malformed_json_and_missing_file(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        read_scene(tmp_path)
    (tmp_path / "scene.json").write_text('{"format": "vantage.scene/1", ')
    with pytest.raises(SceneError, match="not valid JSON"):
        read_scene(tmp_path)


def test_points_in_front_of_a_camera_have_positive_z():
    m = look_at(np.array([1.0, -0.5, -2.0]), np.array([0.0, 0.0, 3.0]))
    rng = np.random.default_rng(0)
    forward = m[2, :3]
    center = -m[:, :3].T @ m[:, 3]
    ahead = center + rng.uniform(0.5, 10, (100, 1)) * forward + rng.normal(0, 0.2, (100, 3))
    behind = center - rng.uniform(0.5, 10, (100, 1)) * forward + rng.normal(0, 0.2, (100, 3))
    assert np.all(world_to_camera(m, ahead)[:, 2] > 0)
    assert np.all(world_to_camera(m, behind)[:, 2] < 0)
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    uv, z = project(K, m, np.array([[0.0, 0.0, 3.0]]))  # the target lands at the principal point
    assert z[0] > 0 and np.allclose(uv[0], [50, 40], atol=1e-9)
