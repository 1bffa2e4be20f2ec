"""COLMAP sparse model importer (binary or text, read through ``pycolmap.Reconstruction``).

A model folder holds ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``; COLMAP >= 3.12 adds ``rigs`` and
``frames``). PATH may be the model folder itself, a ``sparse/`` folder holding ``0/``, or the project folder holding
``sparse/``. Images are looked up where COLMAP puts them: ``<project>/images`` beside ``sparse/``, or ``images_dir``.
The camera model's focal lengths and principal point go into ``K``; any further parameters are kept in the view's
``distortion`` as ``{"model": <COLMAP model name>, "params": [...]}`` (e.g. OPENCV: k1, k2, p1, p2).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from server.errors import SceneError
from server.pipeline.importers.common import resolve_folder, scale_factor
from server.pipeline.scene import Bounds, Camera, Scene, View, checked_rotation, depth_bounds_from_points, image_size

MODEL_PARTS = ("cameras", "images", "points3D")
UNDISTORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def _has(folder: Path, part: str) -> bool:
    return (folder / f"{part}.bin").is_file() or (folder / f"{part}.txt").is_file()


def is_model_dir(folder: Path) -> bool:
    """Whether ``folder`` holds any COLMAP model file (complete or not)."""
    return Path(folder).is_dir() and any(_has(Path(folder), p) for p in MODEL_PARTS)


def find_model_dir(path: str | os.PathLike) -> Path:
    """The COLMAP model folder meant by ``path`` (the model, ``sparse/`` or the project), with a clear error if there
    is none or it is incomplete."""
    path = Path(path)
    if path.is_file():
        path = path.parent
    if not path.is_dir():
        raise SceneError(f"{path} does not exist")
    candidates = [path, path / "0", path / "sparse" / "0", path / "sparse", path / "colmap" / "sparse" / "0"]
    for folder in candidates:
        if is_model_dir(folder):
            missing = [p for p in MODEL_PARTS if not _has(folder, p)]
            if missing:
                have = ", ".join(sorted(f.name for f in folder.iterdir() if f.stem in MODEL_PARTS))
                hint = (
                    " (its poses are in poses_bounds.npy: import it with --format llff)"
                    if (folder.parent.parent / "poses_bounds.npy").is_file()
                    else ""
                )
                raise SceneError(
                    f"{folder} is not a complete COLMAP model: it has {have} but no "
                    f"{' / '.join(m + '.bin|.txt' for m in missing)}{hint}"
                )
            return folder
    raise SceneError(
        f"no COLMAP model in {path}: expected cameras, images and points3D (.bin or .txt) there, "
        f"in sparse/0 or in sparse/"
    )


def project_dir(model_dir: Path) -> Path:
    """The COLMAP project folder of a model: ``<project>/sparse/0`` or ``<project>/sparse``, else the model's folder."""
    model_dir = Path(model_dir)
    if model_dir.parent.name == "sparse" and model_dir.name.isdigit():
        return model_dir.parent.parent
    if model_dir.name == "sparse":
        return model_dir.parent
    return model_dir


def find_images_dir(model_dir: Path, first_name: str | None) -> Path | None:
    """Where COLMAP's images are: ``<project>/images`` (the model is ``<project>/sparse/0`` or ``<project>/sparse``),
    or beside the model; the first folder that holds the model's first image wins."""
    model_dir = Path(model_dir).resolve()
    seen = []
    for base in (model_dir.parent.parent, model_dir.parent, model_dir):
        folder = base / "images"
        if folder.is_dir() and folder not in seen:
            seen.append(folder)
            if first_name is None or (folder / first_name).is_file():
                return folder
    return None


def read_reconstruction(model_dir: Path):
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError) as exc:  # pycolmap raises ValueError for unreadable or inconsistent files
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SceneError(f"pycolmap cannot read the COLMAP model in {model_dir}: {message}") from None


def read_colmap(
    model_dir: str | os.PathLike, images_dir: str | os.PathLike | None = None, *, check_images: bool = True
) -> Scene:
    """Scene of a COLMAP sparse model, with ``points_world`` and LLFF-style depth bounds from its points
    (per view from the points it observes, else from all points in front of it).

    Images that have no pose are listed in ``scene.unregistered``. When an image file is smaller than its camera
    (e.g. ``images_8`` for a full-resolution model) the camera is scaled to it. ``check_images=False`` accepts a
    model whose images are absent (sizes then come from the cameras)."""
    model = find_model_dir(model_dir)
    rec = read_reconstruction(model)
    posed = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    unregistered = sorted(im.name for im in rec.images.values() if not im.has_pose)
    if not posed:
        raise SceneError(f"the COLMAP model in {model} has no posed images")

    folder: Path | None
    if images_dir is not None:
        folder = resolve_folder(project_dir(model), images_dir)
        if not folder.is_dir():
            raise SceneError(f"image folder {folder} does not exist")
    else:
        folder = find_images_dir(model, posed[0].name)
        if folder is None and check_images:
            raise SceneError(
                f"the images of the COLMAP model in {model} are not in <project>/images "
                f"(looked for {posed[0].name!r}); give their folder with --images"
            )
    root = folder.parent if folder is not None else model

    ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    points = np.array([rec.points3D[int(i)].xyz for i in ids]).reshape(-1, 3)
    index_of = {int(pid): k for k, pid in enumerate(ids)}

    views = []
    for im in posed:
        cam = rec.cameras[im.camera_id]
        name = f"{folder.name}/{im.name}" if folder is not None else im.name
        camera = camera_from_colmap(cam, f"image {im.name!r}")
        path = (folder / im.name) if folder is not None else None
        if path is not None and (check_images or path.is_file()):
            if not path.is_file():
                raise SceneError(f"image {im.name!r} of the COLMAP model is not in {folder}")
            w, h = image_size(path)
            if (w, h) != (camera.width, camera.height):
                scale_factor((camera.width, camera.height), (w, h), f"image {name!r}")
                camera = camera.scaled(w, h)
        matrix = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        matrix[:, :3] = checked_rotation(matrix[:, :3], f"image {im.name!r}: cam_from_world")
        observed = [index_of[p.point3D_id] for p in im.points2D if p.has_point3D() and p.point3D_id in index_of]
        bounds = depth_bounds_from_points(points[observed], matrix) if len(observed) >= 5 else None
        if bounds is None:
            bounds = depth_bounds_from_points(points, matrix)
        views.append(View(name, camera, matrix, bounds))

    per_view = [v.bounds for v in views if v.bounds is not None]
    scene_bounds = Bounds(min(b.near for b in per_view), max(b.far for b in per_view)) if per_view else None
    return Scene(
        views,
        units="up-to-scale",
        source="colmap",
        bounds=scene_bounds,
        root=root,
        unregistered=unregistered,
        points_world=points if len(points) else None,
    )


def camera_from_colmap(cam, where: str) -> Camera:
    """Scene camera of a ``pycolmap.Camera``: K from its focal lengths and principal point, the rest as distortion."""
    params = np.asarray(cam.params, dtype=np.float64)
    if not np.all(np.isfinite(params)):
        raise SceneError(f"{where}: camera {cam.camera_id} has a non-finite parameter")
    K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
    model = cam.model.name
    distortion = None
    if model not in UNDISTORTED_MODELS:
        distortion = {"model": model, "params": [float(params[i]) for i in cam.extra_params_idxs()]}
    return Camera(K, int(cam.width), int(cam.height), distortion)


def read_points3D_binary(path: str | Path) -> np.ndarray:
    """XYZ (N, 3) of a COLMAP ``points3D.bin``, read from the documented binary layout.

    pycolmap only reads whole models; this reads the points of a model that lacks ``images.bin`` (as the shared
    LLFF captures do) so that they can still give depth bounds."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SceneError(f"{path} cannot be read ({exc.strerror})") from None
    record = struct.Struct("<Q3d3BdQ")
    try:
        (count,) = struct.unpack_from("<Q", data, 0)
        offset = 8
        xyz = np.empty((count, 3))
        for i in range(count):
            _, x, y, z, _, _, _, _, track_length = record.unpack_from(data, offset)
            xyz[i] = (x, y, z)
            offset += record.size + 8 * track_length
    except (struct.error, MemoryError, ValueError):
        raise SceneError(f"{path} is truncated or not a COLMAP points3D.bin") from None
    if offset != len(data):
        raise SceneError(f"{path} is not a COLMAP points3D.bin ({len(data) - offset} bytes left over)")
    return xyz


def read_points3D(path: str | Path) -> np.ndarray:
    """XYZ (N, 3) of a ``points3D.bin`` or ``points3D.txt`` on its own (no images needed)."""
    path = Path(path)
    if path.suffix == ".bin":
        return read_points3D_binary(path)
    try:
        rows = [
            line.split()[1:4] for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")
        ]
        return np.array(rows, dtype=np.float64).reshape(-1, 3)
    except (OSError, ValueError, UnicodeDecodeError):
        raise SceneError(f"{path} is not a readable COLMAP points3D.txt") from None
