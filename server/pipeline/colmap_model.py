"""A pycolmap model as the scene's numbers: poses, cameras, points and their observations, depth bounds, and the
quality verdict (`server.pipeline.sfm_quality`) with its view-graph check against the database's matches."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from server.pipeline import sfm_quality
from server.pipeline.colmap_util import database
from server.pipeline.scene import Bounds, Camera, View, depth_bounds_from_points

if TYPE_CHECKING:  # (imported where used: pycolmap is a heavy import)
    import pycolmap

VIEW_GRAPH_MIN_INLIERS = 30  # pairs checked against the model need this many verified matches
VIEW_GRAPH_MAX_MATCHES = 300  # matches per pair used for the check


def cam_from_world(image: pycolmap.Image) -> np.ndarray:
    return np.asarray(image.cam_from_world().matrix(), dtype=np.float64)


def registered(rec: pycolmap.Reconstruction) -> dict[str, pycolmap.Image]:
    """{name: image} of the model's images that have a pose."""
    return {img.name: img for img in rec.images.values() if img.has_pose}


def camera_of(cam: pycolmap.Camera) -> Camera:
    """A scene Camera (pinhole K, distortion kept as COLMAP's model + params) from a pycolmap camera."""
    K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
    model = cam.model_name if hasattr(cam, "model_name") else str(cam.model).split(".")[-1]
    extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
    distortion = {"model": model, "params": extra} if extra else None
    return Camera(K, int(cam.width), int(cam.height), distortion)


def points_and_observations(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """All 3D points (N, 3) and, per image id, the indices of the points it observes."""
    ids = list(rec.points3D.keys())
    if not ids:
        return np.zeros((0, 3)), {}
    index = {pid: i for i, pid in enumerate(ids)}
    xyz = np.array([rec.points3D[pid].xyz for pid in ids], dtype=np.float64)
    seen: dict[int, list[int]] = {}
    for pid in ids:
        for el in rec.points3D[pid].track.elements:
            seen.setdefault(el.image_id, []).append(index[pid])
    return xyz, {k: np.asarray(v) for k, v in seen.items()}


def view_bounds(xyz: np.ndarray, seen: dict, image_id: int, cam_from_world: np.ndarray) -> Bounds | None:
    """Depth bounds of one view from the points it observes (all points when it observes fewer than 5)."""
    pts = xyz[seen[image_id]] if image_id in seen and len(seen[image_id]) >= 5 else xyz
    return depth_bounds_from_points(pts, cam_from_world)


def scene_bounds(views: list[View]) -> Bounds | None:
    known = [v.bounds for v in views if v.bounds is not None]
    if not known:
        return None
    return Bounds(min(b.near for b in known), max(b.far for b in known))


def posed_views(scene, poses: np.ndarray, rec: pycolmap.Reconstruction, names: list[str]) -> list[View]:
    """The scene's views with these poses and per-view depth bounds from the model's points (``names``: each view's
    image name in the model)."""
    by_name = {img.name: img for img in rec.images.values()}
    xyz, seen = points_and_observations(rec)
    return [
        View(
            v.name,
            v.camera,
            poses[i],
            view_bounds(xyz, seen, by_name[names[i]].image_id, poses[i]),
            v.ar_world_from_cam,
            dict(v.extra),
        )
        for i, v in enumerate(scene.views)
    ]


def pair_agreements(rec: pycolmap.Reconstruction, db_path: Path) -> list[tuple[str, str, float, int]]:
    """(name a, name b, share of their verified matches the model explains, inliers) for every verified pair of
    registered views with enough inliers, not marked degenerate: the input of the view-graph check
    (`sfm_quality.view_graph_outliers`)."""
    import pycolmap

    reg = {img.image_id: img for img in rec.images.values() if img.has_pose}
    by_name = {img.name: img for img in reg.values()}
    with database(db_path) as db:
        db_names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        rays: dict[str, np.ndarray] = {}
        out = []
        for pid, geom in zip(pair_ids, geoms):
            matches = np.asarray(geom.inlier_matches)
            if len(matches) < VIEW_GRAPH_MIN_INLIERS or geom.config == pycolmap.TwoViewGeometryConfiguration.DEGENERATE:
                continue  # (view-graph calibration marks the pairs it found inconsistent degenerate)
            a, b = pycolmap.pair_id_to_image_pair(pid)
            na, nb = db_names.get(a), db_names.get(b)
            if na is None or nb is None or na not in by_name or nb not in by_name:
                continue
            for name, db_id in ((na, a), (nb, b)):
                if name not in rays:
                    img = by_name[name]
                    keypoints = np.asarray(db.read_keypoints(db_id))[:, :2].astype(np.float64)
                    rays[name] = np.asarray(rec.cameras[img.camera_id].cam_from_img(keypoints))
            if len(matches) > VIEW_GRAPH_MAX_MATCHES:
                matches = matches[np.linspace(0, len(matches) - 1, VIEW_GRAPH_MAX_MATCHES).astype(int)]
            ia, ib = by_name[na], by_name[nb]
            focal = float(rec.cameras[ia.camera_id].mean_focal_length())
            share = sfm_quality.pair_agreement(
                cam_from_world(ia), cam_from_world(ib), rays[na][matches[:, 0]], rays[nb][matches[:, 1]], focal
            )
            out.append((na, nb, share, len(geom.inlier_matches)))
        return out


def model_quality(
    rec: pycolmap.Reconstruction,
    names: list[str],
    ordered: bool,
    ar_centres: dict | None = None,
    db_path: Path | None = None,
) -> sfm_quality.Quality:
    """The quality verdict of a pycolmap model over the input ``names`` (in input order); ``db_path`` (the
    database it was mapped from) adds the view-graph check."""
    reg = registered(rec)
    order = [n for n in names if n in reg]
    poses = np.stack([cam_from_world(reg[n]) for n in order]) if order else np.zeros((0, 3, 4))
    ppv = [reg[n].num_points3D for n in order]
    ar = None
    if ar_centres:
        ar = np.array([ar_centres.get(Path(n).name, [np.nan] * 3) for n in order], dtype=np.float64).reshape(-1, 3)
    n_points = rec.num_points3D()
    reproj = rec.compute_mean_reprojection_error() if n_points else float("inf")
    track = rec.compute_mean_track_length() if n_points else 0.0
    agreements = pair_agreements(rec, db_path) if db_path is not None and order else None
    return sfm_quality.assess(order, poses, len(names), reproj, track, ppv, n_points, ordered, ar, agreements)
