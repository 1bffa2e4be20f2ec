"""nerfstudio / instant-ngp ``transforms.json`` importer.

Each frame's ``transform_matrix`` is camera-to-world in OpenGL axes (x right, y up, z back); the OpenCV pose is
``cam_from_world = inverse(transform_matrix @ diag(1, -1, -1, 1))``. Intrinsics ``fl_x, fl_y, cx, cy, w, h`` are read
from the top level and may be overridden per frame; without ``fl_x`` the field of view ``camera_angle_x`` (and
``camera_angle_y``) gives it (the NeRF-synthetic files). Distortion ``k1, k2, p1, p2`` (and ``k3``, ``k4``) is kept in
the scene as a COLMAP camera model: OPENCV [k1, k2, p1, p2], FULL_OPENCV when k3/k4 are set, OPENCV_FISHEYE [k1..k4] for
``camera_model: OPENCV_FISHEYE``. Poses are up to scale (instant-ngp's ``scale``/``offset`` are applied by that tool at
load time and are not part of the file's world).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from server.errors import SceneError
from server.pipeline.geometry import invert_rigid
from server.pipeline.image_files import IMAGE_EXTENSIONS, list_images
from server.pipeline.importers.common import resolve_folder, scale_factor
from server.pipeline.scene import Camera, Scene, View, checked_rotation, image_size, read_json_file

TRANSFORMS = "transforms.json"
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
INTRINSIC_KEYS = (
    "fl_x",
    "fl_y",
    "cx",
    "cy",
    "w",
    "h",
    "camera_angle_x",
    "camera_angle_y",
    "k1",
    "k2",
    "k3",
    "k4",
    "p1",
    "p2",
    "camera_model",
)


def cam_from_world_from_gl(world_from_cam_gl: np.ndarray) -> np.ndarray:
    """OpenCV ``cam_from_world`` (3x4) of an OpenGL camera-to-world (4x4 or 3x4)."""
    m = np.eye(4)
    arr = np.asarray(world_from_cam_gl, dtype=np.float64)
    m[: arr.shape[0]] = arr
    return invert_rigid(m @ GL_FROM_CV)[:3]


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SceneError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _find_image(base: Path, file_path: str, images_dir: Path | None, at: str) -> Path:
    """The frame's image: ``file_path`` relative to the json's folder (NeRF-synthetic omits the extension), or its
    file name inside ``images_dir``."""
    candidates = []
    if images_dir is not None:
        candidates.append(images_dir / Path(file_path).name)
    rel = Path(file_path)
    candidates.append(rel if rel.is_absolute() else base / rel)
    for c in list(candidates):
        if c.suffix.lower() not in IMAGE_EXTENSIONS:
            candidates += [c.with_name(c.name + ext) for ext in (".png", ".jpg", ".jpeg")]
    for c in candidates:
        if c.is_file():
            return c
    raise SceneError(f"{at}: image file not found (looked for {candidates[0]})")


def read_transforms(path: str | os.PathLike, images_dir: str | os.PathLike | None = None) -> Scene:
    """Scene of a ``transforms.json`` (the file, or the folder holding it). Names are relative to the json's folder."""
    path = Path(path)
    file = path / TRANSFORMS if path.is_dir() else path
    if not file.is_file():
        raise SceneError(f"{file} does not exist; a nerfstudio / instant-ngp capture needs a transforms.json")
    doc = read_json_file(file)
    if not isinstance(doc, dict):
        raise SceneError(f"{file}: the top level must be a JSON object with 'frames'")
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise SceneError(f"{file}: 'frames' must be a non-empty list of {{file_path, transform_matrix}}")
    base = file.parent
    folder = resolve_folder(base, images_dir) if images_dir is not None else None
    if folder is not None and not folder.is_dir():
        raise SceneError(f"image folder {folder} does not exist")
    if folder is not None:
        listed = list_images(folder, recursive=False)
        if not listed:
            raise SceneError(f"image folder {folder} holds no images")
        if len(listed) != len(frames):
            raise SceneError(
                f"{file} has {len(frames)} frames but {folder} holds {len(listed)} images; the counts must match"
            )

    views = []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise SceneError(f"{file}: frames[{i}] must be an object with a 'file_path'")
        fp = frame["file_path"]
        at = f"{file}: frame {fp!r}"
        if "transform_matrix" not in frame:
            raise SceneError(f"{at}: field 'transform_matrix' is missing")
        try:
            T = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{at}: transform_matrix must be a 4x4 matrix of numbers") from None
        if T.shape not in ((4, 4), (3, 4)):
            raise SceneError(f"{at}: transform_matrix must be 4x4, got shape {list(T.shape)}")
        if not np.all(np.isfinite(T)):
            raise SceneError(f"{at}: transform_matrix contains a non-finite number")
        T = T.copy()
        T[:3, :3] = checked_rotation(T[:3, :3], f"{at}: transform_matrix")
        image = _find_image(base, fp, folder, at)
        camera = _camera(
            {**{k: doc[k] for k in INTRINSIC_KEYS if k in doc}, **{k: frame[k] for k in INTRINSIC_KEYS if k in frame}},
            image,
            at,
        )
        name = _name(image, base)
        views.append(View(name, camera, cam_from_world_from_gl(T)))
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise SceneError(f"{file}: image {dup!r} is listed in more than one frame")
    return Scene(views, units="up-to-scale", source="transforms", bounds=None, root=base)


def _camera(fields: dict, image: Path, at: str) -> Camera:
    w_img, h_img = image_size(image)
    w = _number(fields["w"], f"{at}: w") if "w" in fields else float(w_img)
    h = _number(fields["h"], f"{at}: h") if "h" in fields else float(h_img)
    if w <= 0 or h <= 0:
        raise SceneError(f"{at}: w and h must be positive")
    if "fl_x" in fields:
        fx = _number(fields["fl_x"], f"{at}: fl_x")
    elif "camera_angle_x" in fields:
        fx = 0.5 * w / math.tan(0.5 * _number(fields["camera_angle_x"], f"{at}: camera_angle_x"))
    else:
        raise SceneError(f"{at}: no focal length (fl_x, or camera_angle_x) at the top level or in the frame")
    if "fl_y" in fields:
        fy = _number(fields["fl_y"], f"{at}: fl_y")
    elif "camera_angle_y" in fields and "fl_x" not in fields:
        fy = 0.5 * h / math.tan(0.5 * _number(fields["camera_angle_y"], f"{at}: camera_angle_y"))
    else:
        fy = fx
    cx = _number(fields["cx"], f"{at}: cx") if "cx" in fields else w / 2
    cy = _number(fields["cy"], f"{at}: cy") if "cy" in fields else h / 2
    if fx <= 0 or fy <= 0:
        raise SceneError(f"{at}: focal lengths must be positive, got fl_x={fx:g}, fl_y={fy:g}")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    camera = Camera(K, int(round(w)), int(round(h)), _distortion(fields, at))
    if (w_img, h_img) != (camera.width, camera.height):
        scale_factor((camera.width, camera.height), (w_img, h_img), f"image {image.name!r}")
        camera = camera.scaled(w_img, h_img)
    return camera


def _distortion(fields: dict, at: str) -> dict | None:
    k = {
        key: _number(fields[key], f"{at}: {key}") if key in fields else 0.0
        for key in ("k1", "k2", "k3", "k4", "p1", "p2")
    }
    model = str(fields.get("camera_model", "OPENCV")).upper()
    if model == "OPENCV_FISHEYE":
        return {"model": "OPENCV_FISHEYE", "params": [k["k1"], k["k2"], k["k3"], k["k4"]]}
    if not any(k.values()):
        return None
    if k["k3"] or k["k4"]:
        return {"model": "FULL_OPENCV", "params": [k["k1"], k["k2"], k["p1"], k["p2"], k["k3"], k["k4"], 0.0, 0.0]}
    return {"model": "OPENCV", "params": [k["k1"], k["k2"], k["p1"], k["p2"]]}


def _name(image: Path, base: Path) -> str:
    try:
        return image.resolve().relative_to(base.resolve()).as_posix()
    except ValueError:
        return str(image.resolve())
