"""COLMAP text model exporter: ``cameras.txt``, ``images.txt``, ``points3D.txt`` written by pycolmap.

pycolmap (COLMAP >= 3.12) also writes ``rigs.txt`` and ``frames.txt`` (one trivial rig per camera); older COLMAP readers
ignore them. Image names are written relative to the folder that holds the images (COLMAP's ``--image_path``), which is
returned so that callers can point COLMAP at it. Tracks are not part of a scene, so points have empty tracks.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from server.errors import SceneError
from server.pipeline.exporters.llff import LossyExportWarning
from server.pipeline.scene import Camera, Scene


def colmap_camera_params(camera: Camera) -> tuple[str, list[float], str | None]:
    """(COLMAP model name, params, a note when something could not be kept) of a scene camera."""
    import pycolmap

    K = np.asarray(camera.K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    note = None
    dist = camera.distortion
    model, extra = "PINHOLE", []
    if dist is not None:
        name = str(dist.get("model", ""))
        if name in pycolmap.CameraModelId.__members__ and name not in ("INVALID",):
            model, extra = name, [float(x) for x in dist.get("params", [])]
        else:
            note = f"distortion model {name!r} is not a COLMAP camera model; written as PINHOLE"
    probe = pycolmap.Camera.create_from_model_name(1, model, 1.0, camera.width, camera.height)
    n_extra = len(probe.extra_params_idxs())
    if len(extra) != n_extra:
        note = f"{model} needs {n_extra} distortion parameters, the scene has {len(extra)}; written as PINHOLE"
        model, extra, probe = "PINHOLE", [], pycolmap.Camera.create_from_model_name(1, "PINHOLE", 1.0, 1, 1)
    params = np.zeros(len(probe.params))
    focal = probe.focal_length_idxs()
    if len(focal) == 1:
        if abs(fx - fy) > 1e-9 * fx:
            note = f"{model} has one focal length but fx != fy; written with their mean"
        params[focal[0]] = (fx + fy) / 2
    else:
        params[focal[0]], params[focal[1]] = fx, fy
    pp = probe.principal_point_idxs()
    params[pp[0]], params[pp[1]] = cx, cy
    for idx, value in zip(probe.extra_params_idxs(), extra):
        params[idx] = value
    return model, params.tolist(), note


def build_reconstruction(scene: Scene, image_root: Path):
    """A ``pycolmap.Reconstruction`` of the scene; identical cameras are shared."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    cameras: dict[tuple, int] = {}
    notes = []
    for i, view in enumerate(scene.views):
        model, params, note = colmap_camera_params(view.camera)
        if note:
            notes.append(f"image {view.name!r}: {note}")
        key = (model, view.camera.width, view.camera.height, tuple(params))
        if key not in cameras:
            cameras[key] = len(cameras) + 1
            cam = pycolmap.Camera(
                model=model, width=view.camera.width, height=view.camera.height, params=params, camera_id=cameras[key]
            )
            rec.add_camera_with_trivial_rig(cam)
        name = _relative(scene.image_path(i), image_root)
        image = pycolmap.Image(name=name, camera_id=cameras[key], image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(view.cam_from_world, dtype=np.float64)[:3]))
    if scene.points_world is not None:
        gray = np.array([128, 128, 128], dtype=np.uint8)
        for xyz in np.asarray(scene.points_world, dtype=np.float64):
            rec.add_point3D(xyz, pycolmap.Track(), gray)
    if notes:
        more = f" (and {len(notes) - 1} more)" if len(notes) > 1 else ""
        warnings.warn(f"COLMAP export loses information: {notes[0]}{more}", LossyExportWarning, stacklevel=3)
    return rec


def common_image_root(scene: Scene) -> Path:
    """The deepest folder holding every image of the scene."""
    parents = [str(scene.image_path(i).resolve().parent) for i in range(len(scene.views))]
    return Path(os.path.commonpath(parents))


def write_colmap_text(scene: Scene, out_dir: str | os.PathLike) -> Path:
    """Write the scene as a COLMAP text model into ``out_dir``; returns the image folder the names are relative to."""
    if not scene.views:
        raise SceneError("the scene has no images to export")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SceneError(f"{out} exists and is not a folder; a COLMAP model is a folder")
    out.mkdir(parents=True, exist_ok=True)
    root = common_image_root(scene)
    rec = build_reconstruction(scene, root)
    rec.write_text(str(out))
    return root


def _relative(path: Path, root: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), root)).as_posix()
