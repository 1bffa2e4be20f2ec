"""LLFF ``poses_bounds.npy`` exporter (the inverse of :mod:`server.pipeline.importers.llff`)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from server.errors import SceneError
from server.pipeline.geometry import invert_rigid
from server.pipeline.importers.llff import POSES_BOUNDS, world_from_cam_llff
from server.pipeline.scene import Scene, depth_bounds_from_points


class LossyExportWarning(UserWarning):
    """The target format cannot hold something the scene has (LLFF: one focal length, a centred principal point)."""


def poses_bounds_array(scene: Scene) -> np.ndarray:
    """The (N, 17) LLFF array of a scene, rows in the scene's view order.

    ``hwf`` is written at the capture's full resolution when the scene came from LLFF (``scene.extra["llff"]``), so the
    file works with LLFF loaders that divide ``f`` by the downsampling factor; otherwise at the scene's image size."""
    if not scene.views:
        raise SceneError("the scene has no images to export")
    full = scene.extra.get("llff") if isinstance(scene.extra.get("llff"), dict) else None
    rows = []
    lossy = []
    for view in scene.views:
        cam = view.camera
        w, h = cam.width, cam.height
        W, H = (int(full["full_width"]), int(full["full_height"])) if full else (w, h)
        fx, fy = cam.K[0, 0] * W / w, cam.K[1, 1] * H / h
        if abs(fx - fy) > 1e-6 * fx:
            lossy.append(f"image {view.name!r}: fx != fy (LLFF has one focal length; fx is written)")
        if abs(cam.K[0, 2] - w / 2) > 0.5 or abs(cam.K[1, 2] - h / 2) > 0.5:
            lossy.append(f"image {view.name!r}: principal point off the image centre (LLFF assumes the centre)")
        if cam.distortion is not None:
            lossy.append(f"image {view.name!r}: {cam.distortion.get('model')} distortion dropped (LLFF is pinhole)")
        bounds = view.bounds or scene.bounds or depth_bounds_from_points(scene.points_world, view.cam_from_world)
        if bounds is None:
            raise SceneError(
                f"image {view.name!r} has no depth bounds (neither per view nor for the scene) and there "
                f"are no points to compute them; run `vantage poses` first"
            )
        m = np.zeros((3, 5))
        m[:, :4] = world_from_cam_llff(invert_rigid(np.asarray(view.cam_from_world, dtype=np.float64)[:3]))
        m[:, 4] = (H, W, fx)
        rows.append(np.concatenate([m.ravel(), [bounds.near, bounds.far]]))
    if lossy:
        more = f" (and {len(lossy) - 1} more)" if len(lossy) > 1 else ""
        warnings.warn(f"LLFF export loses information: {lossy[0]}{more}", LossyExportWarning, stacklevel=2)
    return np.stack(rows)


def write_llff(scene: Scene, out_path: str | os.PathLike) -> Path:
    """Write ``poses_bounds.npy`` (``out_path`` is the file, or a folder to put it in); returns the file.

    LLFF pairs rows with image files sorted by name, so the views are written in name order."""
    out = Path(out_path)
    file = out if out.suffix == ".npy" else out / POSES_BOUNDS
    file.parent.mkdir(parents=True, exist_ok=True)
    order = sorted(range(len(scene.views)), key=lambda i: Path(scene.views[i].name).name)
    ordered = Scene(
        [scene.views[i] for i in order],
        scene.units,
        scene.source,
        scene.bounds,
        scene.root,
        scene.unregistered,
        scene.points_world,
        scene.extra,
    )
    np.save(file, poses_bounds_array(ordered))
    return file


__all__ = ["write_llff", "poses_bounds_array", "LossyExportWarning"]
