"""An SfM scene and the phone's AR poses: the AR camera centres of a scene's views, and the Sim(3) (robust
Umeyama) that moves an up-to-scale SfM scene into the AR frame (metres)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from server.pipeline.colmap_model import scene_bounds
from server.pipeline.geometry import camera_center
from server.pipeline.scene import Bounds, Scene


def ar_centres_of(scene: Scene) -> dict[str, np.ndarray]:
    """{image file name: AR camera centre (metres)} of a scene's views: from ``ar_world_from_cam`` (column-major,
    translation in elements 12-14) where present, else the pose's centre when the scene is metric."""
    out = {}
    for view in scene.views:
        if view.ar_world_from_cam is not None:
            out[Path(view.name).name] = np.asarray(view.ar_world_from_cam, dtype=np.float64)[12:15]
        elif scene.units == "metric":
            out[Path(view.name).name] = camera_center(np.asarray(view.cam_from_world))
    return out


def make_metric(scene: Scene, ar_centres: dict, seed: int = 0) -> Scene:
    """The SfM scene moved into the AR frame (metres) by a robust Sim(3) of its camera centres onto the AR centres
    of the same images (by file name); unchanged, with the reason recorded, when fewer than 3 match or the fit fails."""
    from guidance.align import ransac_umeyama

    pairs = [(i, ar_centres[Path(v.name).name]) for i, v in enumerate(scene.views) if Path(v.name).name in ar_centres]
    record = scene.extra.setdefault("metric_from_ar", {})
    if len(pairs) < 3:
        record["applied"] = False
        record["reason"] = f"only {len(pairs)} views have AR poses; 3 are needed"
        return scene
    idx = [i for i, _ in pairs]
    src = scene.centers[idx]
    dst = np.stack([np.asarray(c, dtype=np.float64) for _, c in pairs])
    try:
        sim = ransac_umeyama(src, dst, seed=seed)
    except ValueError as exc:
        record["applied"] = False
        record["reason"] = str(exc)
        return scene
    if sim.inliers is None:  # (a robust fit always marks its inliers)
        raise RuntimeError("ransac_umeyama returned a Sim(3) without its inlier mask")
    inliers = int(sim.inliers.sum())
    for view in scene.views:
        view.cam_from_world = sim.transform_cam_from_world(view.cam_from_world)
        if view.bounds is not None:
            view.bounds = Bounds(view.bounds.near * sim.scale, view.bounds.far * sim.scale)
    if scene.points_world is not None:
        scene.points_world = sim.apply(scene.points_world)
    scene.bounds = scene_bounds(scene.views)
    scene.units = "metric"
    record.update(
        {
            "applied": True,
            "scale": float(sim.scale),
            "rms_m": float(sim.rms),
            "inliers": inliers,
            "views_with_ar": len(pairs),
            "note": "sparse/0 stays in the SfM frame; scene.json and points3D.npy are in the AR frame",
        }
    )
    return scene
