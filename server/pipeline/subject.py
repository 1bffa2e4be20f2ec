"""The subject of a capture, from geometry alone, and how a camera frames it (pure functions, no pixels, no I/O).

A photographer who captures 30-40 views of something points every camera at it: the point the basis views' optical
axes pass closest to is the subject's centre (least squares over the rays). A forward-facing capture, whose axes are
nearly parallel, does not pin that point down along the axes; there the centre is taken on the mean viewing axis at
the capture's focus depth. The subject's extent is the sparse 3D points the photographer aimed at (when the scene has
enough of them): those in the middle of many basis frames (the central half of the frame in each direction, in at least
a fifth of the views), not far from that centre. Close-ups of the ears and of the chin each aim at a part, and together
they cover the whole head; the wallpaper beside it sits at the edges of the frames. Without such points the extent is a
sphere sized from how much of the basis frames a subject usually fills. Points that cover too little of the
subject's cross-section (SIFT finds few points on fur, skin or plain paint; a sliver would make a large subject
look small) are not used either.

Projected into any candidate camera, the subject says what no 2D aesthetic scorer can: whether the frame holds all of
it, how big it is, where it sits, and how much of its surface faces the camera (each aimed-at point's normal, from
its neighbours, against the direction to the camera: a rough self-occlusion test). A view of the back or the top of
a head sees little of what the photographer aimed at; such a candidate (facing below ``FramingConfig.min_facing`` of
the best captured view's) *faces away*. A candidate that *cuts* the subject (less than ``FramingConfig.min_inside``
of its projected extent inside the frame, its centre within ``edge_margin`` of an edge, or its extent touching an
edge: closer than ``extent_margin``) never wins over one that frames it whole. A scene may also name its subject
(``scene.json``'s optional top-level ``"subject": {"center": [x, y, z], "radius": r}``); that overrides the estimate.
Or the user marks it: ``"subject": {"marks": [cam_from_world, ...]}``, the phone's poses when its centre was pointed
at the subject ("Mark subject"). Two marks from different places are triangulated; one mark meets the first sparse
points along its axis. The subject is then the aimed-at points joined to that centre (source "marked": the whole
thing the mark is on, not the next thing beside it).

Sparse points miss what SIFT cannot match (a snout's tip, plain fur), and the aimed-at ones include the background
seen around the subject (the wallpaper behind a mounted head). Once the MPIs exist, their depth maps say more
(``foreground_subject``): where the aimed-at points stand out of a background plane (a wall, a floor), the subject is
the dense surface in front of that plane and near those points, kept only where several basis views' depths agree.
That extent is whole (the snout included) and excludes the wall, so a frame that crops the snout cuts the subject.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.pipeline.geometry import camera_center, project, viewing_direction

SUBJECT_FILL = 0.5  # the subject's diameter as a fraction of the basis frames' short side, when no points say more
MIN_POINTS = 30  # fewer aimed-at sparse points than this: use the sphere
MIN_POINT_SPREAD = 0.25  # points whose cross-section (2nd principal axis, std) is below this share of the sphere's
#                          radius say too little
CENTRAL_HALF = 0.25  # "in the middle of a frame": within this fraction of the frame from its centre, each direction
MIN_CENTRAL_SHARE = 0.2  # aimed at: in the middle of at least this share of the basis views
MAX_SEARCH_RADII = 4.0  # and within this many sphere radii of the rays' centre (a far background behind it is not it)
NORMAL_NEIGHBOURS = 16  # a point's normal is the flattest direction of this many nearest points
SPHERE_SAMPLES = 200
CONVERGENCE_MIN_ANGLE_DEG = 8.0  # axes spread less than this (forward-facing): the centre is on the mean axis
MARK_MIN_ANGLE_DEG = 5.0  # marks whose axes spread at least this much (two marks 10 degrees apart) are triangulated
MARK_CONE_DEG = 3.0  # else: the sparse points within this angle of the mark's axis are what it points at
MARK_SEED_RADII = 1.0  # a marked subject grows from the aimed-at points within this many sphere radii of the mark ...
MARK_GROW_RADII = 0.5  # ... through aimed-at points closer than this to it (a wider gap separates two things)
SPARSE_EXTENT_PERCENTILE = 2.0  # the subject's projected extent: the box from this percentile to 100 minus it
#                                 (sparse points have stragglers)
# the subject from the MPIs' depth (``foreground_subject``); fractions are of the sparse subject's radius
PLANE_TOLERANCE = 0.02  # a point within this of the background plane lies on it
MIN_PLANE_SHARE = 0.3  # the plane must hold this share of the scene points near the subject
MIN_AIMED_SHARE = 0.25  # and this share of the aimed-at points must lie on it, and this share stand out of it
FOREGROUND_MARGIN = 0.1  # standing out: this far in front of the plane (on fox, mirror and picture frames are nearer)
CORE_REACH = 0.15  # dense points within this of a standing-out aimed-at point (fox's snout: 0.09-0.13 from them)
DEPTH_AGREEMENT = 0.02  # a dense point agrees with another view when its depth there is within 2 % of that view's
MIN_AGREEING_VIEWS = 3  # kept when this many other basis views agree (lone floaters of one depth map are not)
DENSE_EXTENT_PERCENTILE = 0.5  # fused dense points have few stragglers; 2 % would clip a snout's tip
MAX_DENSE_POINTS = 3000


@dataclass
class Subject:
    """The 3D subject: its centre, points that sample its extent, and where the estimate came from."""

    center_world: np.ndarray  # (3,)
    points_world: np.ndarray  # (M, 3) samples of the subject's extent
    radius: float  # scene units
    source: str  # "points" (aimed-at sparse points) | "depth" (the MPIs' dense foreground, ``foreground_subject``)
    #              | "rays" | "axis" (a sphere there) | "given" | "marked" (the user's marks, ``marked_center``)
    normals_world: np.ndarray | None = None  # (M, 3) outward unit normals of the points, when they are real points
    reference_facing: float | None = None  # the best facing (``facing``) among the basis views
    extent_percentile: float = SPARSE_EXTENT_PERCENTILE  # the projected extent's box: this to 100 minus this

    def to_json(self) -> dict:
        out = {
            "center": np.round(self.center_world, 6).tolist(),
            "radius": round(float(self.radius), 6),
            "source": self.source,
            "points": int(len(self.points_world)),
        }
        if self.reference_facing is not None:
            out["reference_facing"] = round(float(self.reference_facing), 4)
        return out


@dataclass(frozen=True)
class FramingConfig:
    """When a candidate cuts the subject, and how much the subject's placement counts in the viewpoint objective."""

    min_inside: float = 0.95  # share of the subject's projected extent (its 2-98 % box; 0.5-99.5 % from depth) that
    #                           must be inside the frame (the issue said 0.9; on fox, views with 0.93-0.94 inside crop
    #                           the ears and the face)
    edge_margin: float = 0.05  # the projected centre must be at least this far (fraction of the frame) from every edge
    extent_margin: float = 0.01  # and the extent's 2-98 % box this far: a subject that touches the edge is cut (on
    #                              fox, a side view whose box began 0.9 % from the left edge had lost the snout)
    min_facing: float = 0.75  # a candidate facing less of the subject than this share of the best basis view faces away
    #                           (chosen on fox: its views from above the head face 0.58, its frontal ones 0.87-0.91)


@dataclass
class Framing:
    """How each of N cameras frames the subject; arrays of shape (N,)."""

    inside: np.ndarray  # share of the subject's projected extent (its bounding box of points) inside the frame
    center_xy: np.ndarray  # (N, 2) projected centre, fractions of the frame (0..1 inside)
    size: np.ndarray  # area of the projected box inside the frame, as a fraction of the frame
    cuts: np.ndarray  # bool: less than min_inside inside, centre near an edge, or the subject behind the camera
    placement: np.ndarray  # [-1, 1]: centre near a third-line intersection or the middle (+1), near the edges (-1)
    facing: np.ndarray | None = None  # how much of the subject faces the camera, relative to the best basis view
    faces_away: np.ndarray | None = None  # bool: facing below min_facing (seen from behind or above)

    def entry(self, i: int) -> dict:
        out = {
            "inside": round(float(self.inside[i]), 4),
            "center": np.round(self.center_xy[i], 4).tolist(),
            "size": round(float(self.size[i]), 4),
            "cuts": bool(self.cuts[i]),
            "placement": round(float(self.placement[i]), 4),
        }
        if self.facing is not None and self.faces_away is not None:  # (set together)
            out.update(facing=round(float(self.facing[i]), 4), faces_away=bool(self.faces_away[i]))
        return out

    def rejected(self) -> np.ndarray:
        """(N,) bool: the candidate cuts the subject or faces away from it; such a view never wins."""
        return self.cuts if self.faces_away is None else self.cuts | self.faces_away


def ray_convergence(cam_from_world: np.ndarray) -> tuple[np.ndarray, float]:
    """The point closest (least squares) to all the cameras' optical axes, and the axes' angular spread in degrees."""
    m = np.asarray(cam_from_world, dtype=np.float64)
    c = camera_center(m)
    d = viewing_direction(m)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # projectors orthogonal to each axis
    A, b = P.sum(0), np.einsum("nij,nj->i", P, c)
    mean_d = d.mean(0)
    spread = float(np.degrees(np.arccos(np.clip(d @ (mean_d / np.linalg.norm(mean_d)), -1, 1))).max())
    return np.linalg.lstsq(A, b, rcond=None)[0], spread


def marked_center(marks: np.ndarray, points_world: np.ndarray | None, views_center: np.ndarray) -> np.ndarray:
    """Where ``marks`` point (poses whose optical axis the user pointed at the subject): the point their axes pass
    closest to, when two or more cross at MARK_MIN_ANGLE_DEG or more in front of them; else a point on their mean
    axis, at the depth of the nearest sparse points within MARK_CONE_DEG of it (the first surface the axis meets,
    not the wall behind), or where it passes closest to ``views_center`` (the basis views' own estimate)."""
    m = np.asarray(marks, dtype=np.float64)[:, :3]
    origins = camera_center(m)
    axes = viewing_direction(m)
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    if len(m) >= 2:
        center, spread = ray_convergence(m)
        if (
            spread >= MARK_MIN_ANGLE_DEG
            and np.isfinite(center).all()
            and np.all(np.sum((center - origins) * axes, 1) > 0)
        ):
            return center
    origin, axis = origins.mean(0), axes.mean(0) / np.linalg.norm(axes.mean(0))
    if points_world is not None and len(points_world):
        rel = np.asarray(points_world, dtype=np.float64) - origin
        depth = rel @ axis
        off_axis = np.linalg.norm(rel - depth[:, None] * axis, axis=1)
        hit = depth[(depth > 0) & (off_axis <= np.tan(np.radians(MARK_CONE_DEG)) * depth)]
        if len(hit) >= 3:
            first = hit[hit <= 1.25 * np.percentile(hit, 10)]  # the nearest surface along the axis
            return origin + float(np.median(first)) * axis
    return origin + max(float((views_center - origin) @ axis), 1e-6) * axis


def estimate_subject(
    cam_from_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    focus_depth: float,
    points_world: np.ndarray | None = None,
    given: dict | None = None,
) -> Subject:
    """The subject the basis views look at (see the module docstring). ``K``/``width``/``height``: the basis camera."""
    m = np.asarray(cam_from_world, dtype=np.float64)[:, :3]
    centres = camera_center(m)
    if given is not None and "marks" not in given:
        center, radius, source = np.asarray(given["center"], dtype=np.float64), float(given["radius"]), "given"
    else:
        center, spread = ray_convergence(m)
        mean_axis = viewing_direction(m).mean(0)
        mean_axis /= np.linalg.norm(mean_axis)
        ahead = float((center - centres.mean(0)) @ mean_axis)
        source = "rays"
        if len(m) < 2 or spread < CONVERGENCE_MIN_ANGLE_DEG or not np.isfinite(center).all() or ahead <= 0:
            center, source = centres.mean(0) + focus_depth * mean_axis, "axis"
        if given is not None:  # the user's marks say where the subject is; the views' axes only help find its depth
            center, source = marked_center(np.asarray(given["marks"], dtype=np.float64), points_world, center), "marked"
        distance = float(np.median(np.linalg.norm(centres - center, axis=1)))
        f = float(min(K[0, 0], K[1, 1]))
        radius = 0.5 * SUBJECT_FILL * min(width, height) / f * distance  # half the fill of the short side
    pts = None
    if points_world is not None and len(points_world) and source != "given":
        pts = aimed_at_points(np.asarray(points_world, dtype=np.float64), m, K, width, height, center, radius)
        if source == "marked" and pts is not None:
            pts = connected_to(pts, center, radius)
    elif points_world is not None and len(points_world):  # a given subject: the points inside it, when they fill it
        p = np.asarray(points_world, dtype=np.float64)
        near = p[np.linalg.norm(p - center, axis=1) <= radius]
        if len(near) >= MIN_POINTS and _cross_section(near) >= MIN_POINT_SPREAD * radius:
            pts = near[:: max(1, len(near) // 2000)]
    from_points = pts is not None
    if pts is None:
        pts = center + radius * fibonacci_sphere(SPHERE_SAMPLES)
    elif source != "given":  # the aimed-at points say where the subject is better than where the axes cross
        center = np.median(pts, axis=0)
        radius = float(np.linalg.norm(pts - center, axis=1).max())
        source = "marked" if source == "marked" else "points"  # (the points joined to a mark: it keeps its name)
    subject = Subject(center, pts, radius, source)
    if from_points:
        subject.normals_world = point_normals(pts, m, K, width, height)
        subject.reference_facing = float(facing(subject, camera_center(m)).max())
    return subject


def point_normals(
    points_world: np.ndarray,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    neighbours: int = NORMAL_NEIGHBOURS,
) -> np.ndarray:
    """(M, 3) unit normals: the least-spread direction of each point's nearest neighbours, turned towards the
    cameras that have the point in frame (the side it was seen from)."""
    p = np.asarray(points_world, dtype=np.float64)
    k = min(neighbours, len(p))
    sq = np.sum(p**2, axis=1)
    d2 = sq[:, None] + sq[None] - 2 * p @ p.T  # (M, M) without the (M, M, 3) differences
    nn = np.argpartition(d2, k - 1, axis=1)[:, :k]
    q = p[nn] - p[nn].mean(axis=1, keepdims=True)  # (M, k, 3)
    normals = np.linalg.eigh(np.einsum("mki,mkj->mij", q, q))[1][:, :, 0]  # smallest eigenvalue's vector
    seen_from = np.zeros_like(p)
    size = np.array([width, height], dtype=np.float64)
    for pose, centre in zip(cam_from_world, camera_center(cam_from_world)):
        uv, z = project(K, pose, p)
        in_frame = (z > 1e-6) & ((uv >= 0) & (uv < size)).all(axis=1)
        seen_from[in_frame] += centre - p[in_frame]
    flip = np.sum(normals * seen_from, axis=1) < 0
    normals[flip] *= -1
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def facing(subject: Subject, camera_centres: np.ndarray) -> np.ndarray:
    """(N,) how much of the subject's surface faces each camera: the mean over its points of max(0, normal . the
    unit direction to the camera) (1: every point faces it head-on; a sphere's points give about 1/4 from anywhere).
    Ones when the subject has no normals."""
    c = np.asarray(camera_centres, dtype=np.float64).reshape(-1, 3)
    if subject.normals_world is None:
        return np.ones(len(c))
    v = c[:, None] - subject.points_world[None]  # (N, M, 3)
    v /= np.maximum(np.linalg.norm(v, axis=2, keepdims=True), 1e-12)
    return np.clip(np.einsum("nmi,mi->nm", v, subject.normals_world), 0, 1).mean(axis=1)


def aimed_at_points(
    points_world: np.ndarray,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    center: np.ndarray,
    radius: float,
) -> np.ndarray | None:
    """The sparse points in the middle of at least MIN_CENTRAL_SHARE of the basis frames and within MAX_SEARCH_RADII
    sphere radii of ``center``, less stragglers more than twice as far from their median as 90% of them are
    (subsampled to at most ~2000), or None when they are too few or too thin."""
    p = points_world[np.linalg.norm(points_world - center, axis=1) <= MAX_SEARCH_RADII * radius]
    if len(p) < MIN_POINTS:
        return None
    counts = np.zeros(len(p))
    size = np.array([width, height], dtype=np.float64)
    for pose in cam_from_world:
        uv, z = project(K, pose, p)
        counts += (z > 1e-6) & (np.abs(uv / size - 0.5) < CENTRAL_HALF).all(axis=1)
    aimed = p[counts >= MIN_CENTRAL_SHARE * len(cam_from_world)]
    if len(aimed) >= MIN_POINTS:  # a few stragglers far from the rest: background seen past the subject
        d = np.linalg.norm(aimed - np.median(aimed, axis=0), axis=1)
        aimed = aimed[d <= 2.0 * np.percentile(d, 90)]
    if len(aimed) < MIN_POINTS or _cross_section(aimed) < MIN_POINT_SPREAD * radius:
        return None
    return aimed[:: max(1, len(aimed) // 2000)]


def connected_to(points: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray | None:
    """The points joined to those within MARK_SEED_RADII sphere radii of ``center`` by steps shorter than
    MARK_GROW_RADII radii (the thing a mark points at, whole: a mark on a fox's chest takes in its head, a mark on a
    lamp leaves the vase beside it out), or None when too few or too thin."""
    from scipy.spatial import cKDTree

    member = np.linalg.norm(points - center, axis=1) <= MARK_SEED_RADII * radius
    if not member.any():
        return None
    tree, frontier = cKDTree(points), np.flatnonzero(member)
    while len(frontier):
        near = np.unique(np.concatenate(tree.query_ball_point(points[frontier], MARK_GROW_RADII * radius)).astype(int))
        frontier = near[~member[near]]
        member[frontier] = True
    out = points[member]
    if len(out) < MIN_POINTS or _cross_section(out) < MIN_POINT_SPREAD * radius:
        return None
    return out


def _cross_section(points: np.ndarray) -> float:
    """The points' second principal axis (std): how wide the thinner side of their spread is."""
    if len(points) < 3:
        return 0.0
    return float(np.linalg.svd(points - points.mean(0), compute_uv=False)[1] / np.sqrt(len(points)))


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly evenly spread unit vectors (a deterministic sample of the sphere)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def placement_score(center_xy: np.ndarray) -> np.ndarray:
    """[-1, 1] for projected centres (N, 2): +1 at a third-line intersection or the middle (a single subject may sit
    either way), falling off with distance (sigma 0.1 of the frame), -1 at the edges."""
    xy = np.asarray(center_xy, dtype=np.float64).reshape(-1, 2)
    anchors = np.array([(x, y) for x in (1 / 3, 2 / 3) for y in (1 / 3, 2 / 3)] + [(0.5, 0.5)])
    d = np.linalg.norm(xy[:, None] - anchors[None], axis=2).min(1)
    return np.clip(2 * np.exp(-0.5 * (d / 0.1) ** 2) - 1, -1, 1)


def frame_subject(
    subject: Subject,
    K: np.ndarray,
    width: int,
    height: int,
    cam_from_world: np.ndarray,
    config: FramingConfig | None = None,
) -> Framing:
    """Project the subject into each camera (N, 3, 4) of intrinsics ``K`` and size ``width x height``."""
    config = config or FramingConfig()
    poses = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 3, 4)
    size = np.array([width, height], dtype=np.float64)
    inside, centre, area, cuts = (np.zeros(len(poses)) for _ in range(4))
    centre = np.zeros((len(poses), 2))
    for i, pose in enumerate(poses):
        uv_c, z_c = project(K, pose, subject.center_world[None])
        uv, z = project(K, pose, subject.points_world)
        front = z > 1e-6
        if z_c[0] <= 1e-6 or front.mean() < 0.999:
            centre[i] = (0.5, 0.5) if z_c[0] <= 1e-6 else uv_c[0] / size
            cuts[i] = 1
            continue
        xy = uv / size
        q = subject.extent_percentile
        lo, hi = np.percentile(xy, q, axis=0), np.percentile(xy, 100 - q, axis=0)
        box = np.prod(np.maximum(hi - lo, 1e-9))
        inner = np.prod(np.clip(np.minimum(hi, 1) - np.maximum(lo, 0), 0, None))
        inside[i] = inner / box
        centre[i] = uv_c[0] / size
        area[i] = inner
        near_edge = (centre[i] < config.edge_margin).any() or (centre[i] > 1 - config.edge_margin).any()
        touches = (lo < config.extent_margin).any() or (hi > 1 - config.extent_margin).any()
        cuts[i] = float(inside[i] < config.min_inside or near_edge or touches)
    framing = Framing(inside, centre, area, cuts.astype(bool), placement_score(centre))
    if subject.normals_world is not None and subject.reference_facing:
        framing.facing = facing(subject, camera_center(poses)) / subject.reference_facing
        framing.faces_away = framing.facing < config.min_facing
    return framing


@dataclass
class DepthView:
    """A basis view's depth map (z along the camera axis, at the pixel centres of ``K``) and its pose."""

    K: np.ndarray
    cam_from_world: np.ndarray  # 3x4
    depth: np.ndarray  # (h, w)


def background_plane(points_world: np.ndarray, seed: int = 0, iterations: int = 400, tolerance: float = 1.0):
    """The plane (unit normal n, offset o: n.x + o = 0) holding the most ``points_world`` within ``tolerance``
    (RANSAC with a fixed seed), and the share it holds; None for fewer than 3 points."""
    p = np.asarray(points_world, dtype=np.float64)
    if len(p) < 3:
        return None
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        count = int((np.abs(p @ n - n @ a) < tolerance).sum())
        if count > best_count:
            best, best_count = (n, float(-n @ a)), count
    if best is None:
        return None
    return best[0], best[1], best_count / len(p)


def fused_points(views: list[DepthView]) -> tuple[np.ndarray, np.ndarray]:
    """Every depth pixel of every view in world coordinates (M, 3), and how many other views agree with it (M,):
    it projects in front of them, inside their frame, at their depth within ``DEPTH_AGREEMENT``."""
    pts, src = [], []
    for i, v in enumerate(views):
        h, w = v.depth.shape
        y, x = np.mgrid[0:h, 0:w]
        rays = np.linalg.inv(v.K) @ np.stack([x.ravel() + 0.5, y.ravel() + 0.5, np.ones(x.size)])
        cam = rays * v.depth.ravel()
        R, t = v.cam_from_world[:, :3], v.cam_from_world[:, 3:]
        ok = np.isfinite(v.depth.ravel()) & (v.depth.ravel() > 0)
        pts.append((R.T @ (cam - t)).T[ok])
        src.append(np.full(int(ok.sum()), i))
    p, s = np.concatenate(pts), np.concatenate(src)
    agree = np.zeros(len(p), int)
    for j, v in enumerate(views):
        uv, z = project(v.K, v.cam_from_world, p)
        h, w = v.depth.shape
        u, r = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (s != j) & (z > 1e-9) & (u >= 0) & (u < w) & (r >= 0) & (r < h)
        there = v.depth[np.clip(r, 0, h - 1), np.clip(u, 0, w - 1)]
        agree += ok & (np.abs(there - z) < DEPTH_AGREEMENT * np.maximum(z, 1e-12))
    return p, agree


def foreground_subject(
    subject: Subject, points_world: np.ndarray | None, views: list[DepthView], K, width: int, height: int
) -> Subject | None:
    """The subject as the dense surface in front of its background plane (see the module docstring), or None when
    the capture has no such plane, the aimed-at points do not stand out of it, or the depth maps say too little;
    ``K``/``width``/``height``: the basis camera (for the normals)."""
    from_points = subject.source == "points" or (subject.source == "marked" and subject.normals_world is not None)
    if not from_points or points_world is None or len(views) < MIN_AGREEING_VIEWS + 1:
        return None
    r, c = subject.radius, subject.center_world
    p = np.asarray(points_world, dtype=np.float64)
    near = p[np.linalg.norm(p - c, axis=1) <= 2 * r]
    plane = background_plane(near, tolerance=PLANE_TOLERANCE * r)
    if plane is None or plane[2] < MIN_PLANE_SHARE:
        return None
    n, o, _ = plane
    poses = np.stack([v.cam_from_world for v in views])
    if np.median(camera_center(poses) @ n + o) < 0:  # the cameras' side is "in front"
        n, o = -n, -o
    height_of = subject.points_world @ n + o
    core = subject.points_world[height_of > FOREGROUND_MARGIN * r]
    on_plane = np.abs(height_of) < PLANE_TOLERANCE * r
    if on_plane.mean() < MIN_AIMED_SHARE or len(core) < max(MIN_POINTS, MIN_AIMED_SHARE * len(height_of)):
        return None
    from scipy.spatial import cKDTree

    dense, agree = fused_points(views)
    keep = (agree >= MIN_AGREEING_VIEWS) & (dense @ n + o > FOREGROUND_MARGIN * r)
    dense = dense[keep]
    if len(dense):
        dense = dense[cKDTree(core).query(dense, distance_upper_bound=CORE_REACH * r)[0] <= CORE_REACH * r]
    if len(dense) < 10 * MIN_POINTS or _cross_section(dense) < MIN_POINT_SPREAD * _cross_section(core):
        return None
    dense = dense[:: max(1, int(np.ceil(len(dense) / MAX_DENSE_POINTS)))]
    center = np.median(dense, axis=0)
    out = Subject(
        center,
        dense,
        float(np.percentile(np.linalg.norm(dense - center, axis=1), 99)),
        "depth",
        extent_percentile=DENSE_EXTENT_PERCENTILE,
    )
    out.normals_world = point_normals(dense, poses, K, width, height)
    out.reference_facing = float(facing(out, camera_center(poses)).max())
    return out
