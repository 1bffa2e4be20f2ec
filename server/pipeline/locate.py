"""Localize a photo against a scene whose poses are known: SIFT, 2D-3D matches, pycolmap absolute pose (RANSAC).

A phone's AR session has its own world origin; when a new one starts (Exit + Start AR, a reload, Android ending the
session), its poses must be mapped into the scene frame before they mean anything. This module gives the scene-frame
``cam_from_world`` of a photo: the basis views' SIFT features are matched pairwise, triangulated with the known poses
(no bundle adjustment: the poses are the truth the scene is built on), and a query photo's features are matched to
those 3D points and handed to ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC + refinement) with the
photo's own intrinsics. The map is built once per set of basis views and reused for every query.

Pixel coordinates follow COLMAP (origin at the top-left pixel's corner): OpenCV keypoints get +0.5.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from server.errors import VantageError

MAX_SIDE = 1024  # features are extracted at most this large (phone photos are scaled down; coordinates scaled back)
MAX_FEATURES = 4000
RATIO = 0.8  # Lowe's ratio test
NEIGHBOURS = 6  # each basis view is triangulated with its nearest views (by camera centre)
MIN_TRIANGULATION_DEG = 0.4
MAX_REPROJ_PX = 2.0  # of a triangulated point, in each of its two views (at feature resolution)
MIN_INLIERS = 30  # a pose with fewer RANSAC inliers is not trusted


class LocateError(VantageError):
    """A photo or a scene that cannot be used for localization (a clear message for the user)."""


@dataclass
class Features:
    """Keypoints (N, 2; COLMAP pixel coordinates of the full-size image) and RootSIFT descriptors (N, 128)."""

    xy: np.ndarray
    desc: np.ndarray


@dataclass
class MapView:
    """One basis view of the map: its intrinsics, pose, features and, per keypoint, the triangulated point."""

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray  # 3x4
    features: Features
    estimates: list = field(default_factory=list, repr=False)  # [(kp index array, xyz (n, 3), other view index)]


@dataclass
class Localization:
    """The result of one query: ``cam_from_world`` (3x4, scene frame) when ``success``, else None."""

    success: bool
    cam_from_world: np.ndarray | None
    inliers: int
    matches: int
    message: str = ""
    centre_std_m: float | None = None  # how far off the camera centre is likely to be (RMS, scene units)

    def to_json(self) -> dict:
        return {
            "success": self.success,
            "inliers": int(self.inliers),
            "matches": int(self.matches),
            "cam_from_world": None if self.cam_from_world is None else np.asarray(self.cam_from_world).tolist(),
            "message": self.message,
            "centre_std_m": None if self.centre_std_m is None else round(float(self.centre_std_m), 5),
        }


# ---------------------------------------------------------------- features


_SIFT = None


def _sift():
    global _SIFT
    if _SIFT is None:
        _SIFT = cv2.SIFT_create(nfeatures=MAX_FEATURES, contrastThreshold=0.02)
    return _SIFT


def extract(image_rgb: np.ndarray) -> Features:
    """SIFT on the grey image (scaled to at most MAX_SIDE), RootSIFT descriptors, COLMAP pixel coordinates."""
    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] < 3 or img.shape[0] < 16 or img.shape[1] < 16:
        raise LocateError(f"a photo of shape {img.shape} is not an RGB image of at least 16 x 16 pixels")
    grey = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
    scale = min(1.0, MAX_SIDE / max(grey.shape))
    if scale < 1.0:
        grey = cv2.resize(
            grey, (round(grey.shape[1] * scale), round(grey.shape[0] * scale)), interpolation=cv2.INTER_AREA
        )
    kps, desc = _sift().detectAndCompute(grey, None)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
    xy = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) / scale
    desc = desc / (np.abs(desc).sum(axis=1, keepdims=True) + 1e-7)
    return Features(xy, np.sqrt(desc).astype(np.float32))


def _flann():
    return cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})  # KD-trees: fast, near-exact for SIFT


def match(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = RATIO) -> np.ndarray:
    """(M, 2) index pairs a -> b that pass the ratio test and are mutual nearest neighbours."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), int)
    ab = _ratio_matches(_flann().knnMatch(desc_a, desc_b, k=2), ratio)
    ba = _ratio_matches(_flann().knnMatch(desc_b, desc_a, k=2), 1.0)
    back = dict(ba)
    pairs = [(a, b) for a, b in ab if back.get(b) == a]
    return np.array(pairs, dtype=int).reshape(-1, 2)


def _ratio_matches(knn, ratio: float) -> list[tuple[int, int]]:
    return [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]


# ---------------------------------------------------------------- geometry (pure)


def _center(cam_from_world: np.ndarray) -> np.ndarray:
    m = np.asarray(cam_from_world, dtype=np.float64)
    return -m[:3, :3].T @ m[:3, 3]


def _project(K, cam_from_world, xyz) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(cam_from_world, dtype=np.float64)
    p = xyz @ m[:3, :3].T + m[:3, 3]
    z = p[:, 2]
    uv = (p @ np.asarray(K, dtype=np.float64).T)[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
    return uv, z


def triangulate_pair(
    K_a,
    cam_from_world_a,
    xy_a,
    K_b,
    cam_from_world_b,
    xy_b,
    max_reproj_px: float = MAX_REPROJ_PX,
    min_angle_deg: float = MIN_TRIANGULATION_DEG,
):
    """Points (n, 3) from matched pixels of two views with known poses, and the mask of the matches kept
    (in front of both cameras, reprojection below ``max_reproj_px`` in both, rays at least ``min_angle_deg`` apart)."""
    P_a = np.asarray(K_a) @ np.asarray(cam_from_world_a)[:3]
    P_b = np.asarray(K_b) @ np.asarray(cam_from_world_b)[:3]
    X = cv2.triangulatePoints(P_a, P_b, xy_a.T.astype(np.float64), xy_b.T.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = (X[:3] / X[3]).T
    uv_a, z_a = _project(K_a, cam_from_world_a, xyz)
    uv_b, z_b = _project(K_b, cam_from_world_b, xyz)
    ray_a = xyz - _center(cam_from_world_a)
    ray_b = xyz - _center(cam_from_world_b)
    cos = np.sum(ray_a * ray_b, axis=1) / (np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1) + 1e-12)
    keep = (
        np.isfinite(xyz).all(axis=1)
        & (z_a > 0)
        & (z_b > 0)
        & (np.linalg.norm(uv_a - xy_a, axis=1) < max_reproj_px)
        & (np.linalg.norm(uv_b - xy_b, axis=1) < max_reproj_px)
        & (cos < np.cos(np.radians(min_angle_deg)))
    )
    return xyz, keep


def neighbour_pairs(cam_from_worlds: list[np.ndarray], k: int = NEIGHBOURS) -> list[tuple[int, int]]:
    """Each view with its ``k`` nearest views by camera centre (pairs i < j, each once)."""
    centres = np.stack([_center(m) for m in cam_from_worlds])
    d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    pairs = set()
    for i in range(len(centres)):
        for j in np.argsort(d[i])[1 : k + 1]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


# ---------------------------------------------------------------- the map


@dataclass
class LocalizationMap:
    """The basis views with their features and triangulated points: what queries are localized against."""

    views: list[MapView]

    @property
    def points(self) -> int:
        """Triangulated observations (a keypoint of a view with a 3D point; one point seen twice counts twice)."""
        return sum(sum(len(k) for k, _, _ in v.estimates) for v in self.views)

    _indexes: dict = field(default_factory=dict, repr=False)

    def index(self, exclude: int | None = None):
        """(descriptors, xyz, FLANN matcher) of every triangulated keypoint of every view (leaving out ``exclude``),
        built once and kept: queries match against all views at once."""
        if exclude not in self._indexes:
            descs, xyzs = [], []
            for i, view in enumerate(self.views):
                if i == exclude:
                    continue
                kp, pts = self.view_points(i, exclude)
                descs.append(view.features.desc[kp])
                xyzs.append(pts)
            desc = np.concatenate(descs) if descs else np.zeros((0, 128), np.float32)
            xyz = np.concatenate(xyzs) if xyzs else np.zeros((0, 3))
            matcher = _flann()
            if len(desc) >= 2:
                matcher.add([desc])
                matcher.train()
            self._indexes[exclude] = (desc, xyz, matcher)
        return self._indexes[exclude]

    def view_points(self, i: int, exclude: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(keypoint indices, xyz) of view ``i``: the mean of its keypoints' estimates, leaving out pairs with
        ``exclude``."""
        parts = [(kp, xyz) for kp, xyz, other in self.views[i].estimates if other != exclude]
        if not parts:
            return np.zeros(0, int), np.zeros((0, 3))
        kp = np.concatenate([p[0] for p in parts])
        xyz = np.concatenate([p[1] for p in parts])
        keys, inverse = np.unique(kp, return_inverse=True)
        sums = np.zeros((len(keys), 3))
        np.add.at(sums, inverse, xyz)
        return keys, sums / np.bincount(inverse, minlength=len(keys))[:, None]


def build_map(
    names: list[str],
    images: list,
    Ks: list[np.ndarray],
    cam_from_worlds: list[np.ndarray],
    features: list[Features] | None = None,
    pair_cache: dict | None = None,
    keys: list[str] | None = None,
) -> LocalizationMap:
    """Features of every basis view (or the given ones), matched with each view's nearest views and triangulated
    with the known poses. With ``pair_cache`` (and a ``keys`` entry per view that changes with its image and pose),
    pairs already triangulated are reused: adding a view costs its own pairs only."""
    if len(names) < 2:
        raise LocateError(f"localization needs a scene of at least 2 views with poses, this one has {len(names)}")
    feats = features if features is not None else [extract(img) for img in images]
    views = [
        MapView(n, np.asarray(K, dtype=np.float64), np.asarray(m, dtype=np.float64)[:3], f)
        for n, K, m, f in zip(names, Ks, cam_from_worlds, feats)
    ]
    for i, j in neighbour_pairs([v.cam_from_world for v in views]):
        a, b = views[i], views[j]
        key = (keys[i], keys[j]) if pair_cache is not None and keys is not None else None
        if key is not None and pair_cache is not None and key in pair_cache:
            kp_a, kp_b, xyz = pair_cache[key]
        else:
            kp_a, kp_b, xyz = _triangulated_pair(a, b)
            if key is not None and pair_cache is not None:
                pair_cache[key] = (kp_a, kp_b, xyz)
        if len(xyz):
            a.estimates.append((kp_a, xyz, j))
            b.estimates.append((kp_b, xyz, i))
    return LocalizationMap(views)


def _triangulated_pair(a: MapView, b: MapView) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keypoints of a, keypoints of b, xyz) of the matches of two views that triangulate well."""
    pairs = match(a.features.desc, b.features.desc)
    if len(pairs) < 8:
        return np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3))
    xyz, keep = triangulate_pair(
        a.K, a.cam_from_world, a.features.xy[pairs[:, 0]], b.K, b.cam_from_world, b.features.xy[pairs[:, 1]]
    )
    return pairs[keep, 0], pairs[keep, 1], xyz[keep]


def map_from_scene(scene) -> LocalizationMap:
    """The map of a ``server.pipeline.scene.Scene`` (its views' images, K and cam_from_world)."""
    return build_map(
        [v.name for v in scene.views],
        [scene.load_pinhole_image(i) for i in range(len(scene.views))],
        [v.camera.K for v in scene.views],
        [v.cam_from_world for v in scene.views],
    )


def _max_error_px(width: int, height: int) -> float:
    return max(4.0, 0.006 * max(width, height))


def localize(
    world_map: LocalizationMap,
    image_rgb: np.ndarray,
    K: np.ndarray,
    exclude: int | None = None,
    features: Features | None = None,
    min_inliers: int = MIN_INLIERS,
    seed: int = 0,
) -> Localization:
    """Scene-frame ``cam_from_world`` of a photo with intrinsics ``K``; ``exclude`` leaves one map view out (its
    features and every point it helped triangulate: leave-one-out evaluation)."""
    import pycolmap

    h, w = np.asarray(image_rgb).shape[:2]
    f = features if features is not None else extract(image_rgb)
    desc, xyz, matcher = world_map.index(exclude)
    xy_all, xyz_all = np.zeros((0, 2)), np.zeros((0, 3))
    if len(desc) >= 2 and len(f.desc) >= 1:
        knn = [m for m in matcher.knnMatch(f.desc, k=2) if len(m) == 2]
        q = np.array([m[0].queryIdx for m in knn], dtype=int)
        first = np.array([m[0].trainIdx for m in knn], dtype=int)
        second = np.array([m[1].trainIdx for m in knn], dtype=int)
        d1 = np.array([m[0].distance for m in knn])
        d2 = np.array([m[1].distance for m in knn])
        # the same 3D point seen in several views has near-identical descriptors: that is no ambiguity
        same_point = np.linalg.norm(xyz[first] - xyz[second], axis=1) < 0.01 * np.linalg.norm(xyz[first], axis=1) + 1e-9
        keep = (d1 < RATIO * d2) | same_point
        keep_q, keep_m = q[keep], first[keep]
        xy_all, xyz_all = f.xy[keep_q], xyz[keep_m]
    n = len(xy_all)
    if n < max(6, min_inliers):
        return Localization(False, None, 0, n, f"could not localize: {n} matches")
    K = np.asarray(K, dtype=np.float64)
    camera = pycolmap.Camera(model="PINHOLE", width=int(w), height=int(h), params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = _max_error_px(w, h)
    options.ransac.random_seed = seed
    result = pycolmap.estimate_and_refine_absolute_pose(xy_all, xyz_all, camera, options, return_covariance=True)
    if result is None:
        return Localization(False, None, 0, n, f"could not localize: {n} matches, no consistent pose")
    inliers = int(result["num_inliers"])
    if inliers < min_inliers:
        return Localization(False, None, inliers, n, f"could not localize: {n} matches, {inliers} consistent")
    cam_from_world = np.asarray(result["cam_from_world"].matrix(), dtype=np.float64)
    mask = np.asarray(result["inlier_mask"], dtype=bool)
    std = centre_std(cam_from_world, result.get("covariance"), K, xy_all[mask], xyz_all[mask])
    return Localization(True, cam_from_world, inliers, n, centre_std_m=std)


def centre_std(cam_from_world: np.ndarray, covariance, K: np.ndarray, xy: np.ndarray, xyz: np.ndarray) -> float | None:
    """The RMS error to expect of the camera centre: COLMAP's pose covariance (for 1 px of noise, tangent space
    [rotation, translation] of cam_from_world) carried to the centre c = -R^T t and scaled by the inliers' actual
    reprojection noise. With few or clustered points the turn and the sideways shift trade off; this says how much.
    On the e2e's synthetic captures it tracks the true error to within a factor of about 2."""
    if covariance is None:
        return None
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape != (6, 6) or not np.isfinite(cov).all() or len(xy) < 6:
        return None
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    t_cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    J = np.hstack([-R.T @ t_cross, -R.T])  # d(centre) / d[rotation, translation] for R' = exp(w) R, t' = t + dt
    uv, _ = _project(K, cam_from_world, xyz)
    noise_px = float(np.sqrt(np.mean(np.sum((uv - xy) ** 2, axis=1)) / 2))  # per axis
    return float(np.sqrt(max(np.trace(J @ cov @ J.T), 0.0)) * max(noise_px, 0.1))


# ---------------------------------------------------------------- a long-lived localizer (the server's worker process)


_FEATURES: dict[str, Features] = {}  # by image path: a basis view's features are extracted once
_MAPS: dict[str, tuple[tuple, LocalizationMap]] = {}  # by session: the map of its current set of views
_PAIRS: dict[tuple[str, str], tuple] = {}  # triangulated pairs, by the two views' image and pose
_MAX_MAPS = 4
_MAX_PAIRS = 4000


def _load_rgb(path: str) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise LocateError(f"the image {path} could not be read")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def cached_map(key: str, views: list[dict]) -> LocalizationMap:
    """The map of ``views`` ({"id", "path", "K", "cam_from_world"}), rebuilt only when the set of views changes."""
    signature = tuple((v["id"], v["path"]) for v in views)
    hit = _MAPS.get(key)
    if hit is not None and hit[0] == signature:
        return hit[1]
    feats = []
    for v in views:
        if v["path"] not in _FEATURES:
            _FEATURES[v["path"]] = extract(_load_rgb(v["path"]))
        feats.append(_FEATURES[v["path"]])
    keys = [
        f"{v['path']}|{np.round(np.asarray(v['cam_from_world'], float), 9).tobytes().hex()}|"
        f"{np.round(np.asarray(v['K'], float), 6).tobytes().hex()}"
        for v in views
    ]
    if len(_PAIRS) > _MAX_PAIRS:
        _PAIRS.clear()
    world_map = build_map(
        [v["id"] for v in views],
        [None] * len(views),
        [np.asarray(v["K"]) for v in views],
        [np.asarray(v["cam_from_world"]) for v in views],
        features=feats,
        pair_cache=_PAIRS,
        keys=keys,
    )
    world_map.index()
    _MAPS.pop(key, None)
    _MAPS[key] = (signature, world_map)
    while len(_MAPS) > _MAX_MAPS:  # (features stay cached by path: a session that comes back rebuilds only pairs)
        _MAPS.pop(next(iter(_MAPS)))
    return world_map


def localize_request(spec: dict) -> dict:
    """One request of the server's localizer process: build (or reuse) the session's map, localize ``spec["photo"]``
    with ``spec["K"]`` (or only warm the map when there is no photo). Plain JSON in and out."""
    import time

    t0 = time.perf_counter()
    world_map = cached_map(spec["key"], spec["views"])
    built = time.perf_counter() - t0
    if not spec.get("photo"):
        return {"warmed": True, "map_seconds": round(built, 3)}
    loc = localize(world_map, _load_rgb(spec["photo"]), np.asarray(spec["K"], dtype=np.float64))
    return {**loc.to_json(), "map_seconds": round(built, 3), "seconds": round(time.perf_counter() - t0, 3)}
