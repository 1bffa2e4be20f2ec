"""Candidate camera poses around a subject, from the basis views alone (pure geometry, no I/O).

Three families, as the thesis (section 4.1.4) and the product brief describe:

* a 2D **grid** of positions in the *mean camera frame* (the mean of the basis camera centres, oriented by the rotation
  average of the basis orientations), spanning the basis views' extent plus a margin, each with the mean orientation;
* a **semi-cylinder** (arc) of positions around the subject at the focus depth, each looking at the subject;
* at every grid position, small **orientation offsets** (yaw and pitch about the camera's own axes).

Everything is ``cam_from_world`` in the OpenCV frame (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from server.pipeline.geometry import camera_center, look_at

KIND_GRID = "grid"
KIND_ARC = "arc"
KIND_REFINE = "refine"
KIND_BASIS = "basis"

DEFAULT_GRID = (9, 5)  # positions along the mean camera's x and y
# (yaw, pitch), when no camera is known
DEFAULT_OFFSETS_DEG = ((0.0, 0.0), (-6.0, 0.0), (6.0, 0.0), (0.0, -5.0), (0.0, 5.0))
AUTO_FOV_FRACTION = 0.03  # automatic offsets: this much of the field of view ...
AUTO_SPREAD_FRACTION = 0.5  # ... plus this much of the basis orientations' spread around the mean
AUTO_RANGE_DEG = (1.0, 10.0)
DEFAULT_ARC = (9, 3)  # angles x heights


@dataclass(frozen=True)
class CandidateConfig:
    """How many candidates, and where. The defaults give 9*5*5 + 9*3 = 252 candidates."""

    grid: tuple[int, int] = DEFAULT_GRID  # (nx, ny) positions on the grid
    margin: float = 0.15  # grid (and arc) extent beyond the basis views', as a fraction of that extent
    # (yaw, pitch) at each grid position; None = automatic: 0 and +-(3% of the field of view + half the spread of the
    # basis orientations), as far as the basis frusta reach without holes (see auto_offsets)
    offsets_deg: tuple[tuple[float, float], ...] | None = None
    arc: tuple[int, int] = DEFAULT_ARC  # (angles, heights) on the semi-cylinder; (0, 0) for none
    arc_span_deg: float | None = None  # total angle of the arc; None = the basis views' angular extent plus the margin
    min_extent: float = 1e-3  # smallest grid extent (scene units) along an axis, for captures along a line
    # base orientation at a grid position: "local" = the rotation average of the basis orientations weighted by their
    # centres' distance (the mean orientation for a forward-facing capture, turned towards the subject for a converging
    # one, so candidates stay inside the basis frusta); "mean" = the mean orientation everywhere (the thesis)
    orientation: str = "local"
    # how far from its nearest captured camera a candidate may stand, as a multiple of that camera's render reach
    # (``render_reach``: LLFF's sampling bound, the nearest content moving at most one plane's worth of pixels per
    # plane); beyond it a rendering is extrapolated, not a view, and the candidate is not ranked. None = no limit
    reach: float | None = 1.0

    @property
    def count(self) -> int:
        n_offsets = len(self.offsets_deg) if self.offsets_deg is not None else 5
        return self.grid[0] * self.grid[1] * n_offsets + self.arc[0] * self.arc[1]


@dataclass
class CandidateSet:
    """Candidate poses with where each came from; arrays are aligned on the first axis."""

    cam_from_world: np.ndarray  # (N, 3, 4)
    kind: np.ndarray  # (N,) str: "grid" | "arc"
    cell: np.ndarray  # (N, 2) int: (row, col) on its family's lattice (grid: y index, x index; arc: height, angle)
    yaw_deg: np.ndarray  # (N,) orientation offset (grid) or angle around the subject (arc)
    pitch_deg: np.ndarray  # (N,)
    mean_cam_from_world: np.ndarray  # 3x4, the mean camera
    grid_x: np.ndarray  # (nx,) grid coordinates along the mean camera's x
    grid_y: np.ndarray  # (ny,) ... and y
    arc_angles_deg: np.ndarray  # (na,)
    arc_heights: np.ndarray  # (nh,)
    focus_depth: float
    subject_world: np.ndarray  # (3,) the point the arc turns around (mean camera centre + focus depth forward)
    step: float  # grid spacing (the larger of x and y), scene units
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.cam_from_world)

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) of the grid: (ny, nx)."""
        return len(self.grid_y), len(self.grid_x)

    def grid_coordinates(self, cam_from_world: np.ndarray) -> np.ndarray:
        """(x, y) of camera centres in the mean camera frame, (..., 2): where they fall on the heat-map."""
        return positions_in_frame(self.mean_cam_from_world, camera_center(cam_from_world))[..., :2]


# ---------------------------------------------------------------- frames


def mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """Rotation average (quaternion mean, Markley et al.) of (N, 3, 3) rotations; robust to quaternion sign flips."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(rotations, dtype=np.float64)).mean().as_matrix()


def local_rotations(basis_cam_from_world: np.ndarray, centers_world: np.ndarray, sigma: float) -> np.ndarray:
    """``cam_from_world`` rotations (M, 3, 3) at ``centers_world`` (M, 3): Gaussian-weighted (by distance to the basis
    centres, ``sigma``) rotation averages of the basis orientations."""
    from scipy.spatial.transform import Rotation

    basis = np.asarray(basis_cam_from_world, dtype=np.float64)
    rots = Rotation.from_matrix(basis[:, :3, :3])
    c = camera_center(basis)
    out = []
    for p in np.asarray(centers_world, dtype=np.float64).reshape(-1, 3):
        d2 = ((c - p) ** 2).sum(1)
        w = np.exp(-(d2 - d2.min()) / (2 * sigma**2))  # shifted so the nearest view always has weight 1
        out.append(rots.mean(weights=w).as_matrix())
    return np.stack(out)


def mean_camera(cam_from_worlds: np.ndarray) -> np.ndarray:
    """``cam_from_world`` 3x4 of the mean camera: centre = mean of the centres, orientation = rotation average."""
    m = np.asarray(cam_from_worlds, dtype=np.float64)
    if m.ndim != 3 or len(m) == 0:
        raise ValueError("mean_camera needs a non-empty stack of poses")
    R = mean_rotation(m[:, :3, :3])
    C = camera_center(m).mean(axis=0)
    return np.concatenate([R, (-R @ C)[:, None]], axis=1)


def positions_in_frame(frame_from_world: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """Points (..., 3) in world coordinates expressed in a camera frame."""
    f = np.asarray(frame_from_world, dtype=np.float64)
    return np.asarray(points_world, dtype=np.float64) @ f[:3, :3].T + f[:3, 3]


def pose_at(frame_from_world: np.ndarray, position_in_frame: np.ndarray, R_frame_from_cam: np.ndarray) -> np.ndarray:
    """``cam_from_world`` of a camera at a position given in a frame, rotated relative to that frame."""
    f = np.asarray(frame_from_world, dtype=np.float64)
    R_fw, t_fw = f[:3, :3], f[:3, 3]
    center_world = R_fw.T @ (np.asarray(position_in_frame, dtype=np.float64) - t_fw)
    R_cw = np.asarray(R_frame_from_cam).T @ R_fw  # cam_from_frame @ frame_from_world
    return np.concatenate([R_cw, (-R_cw @ center_world)[:, None]], axis=1)


def offset_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """``base_from_cam`` of a camera turned by yaw (positive = right) then tilted by pitch (positive = up).

    OpenCV axes: turning right moves +z towards +x; tilting up moves +z towards -y.
    """
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return ry @ rx


def turned(cam_from_world: np.ndarray, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """The same camera centre, turned about its own axes (see :func:`offset_rotation`)."""
    m = np.asarray(cam_from_world, dtype=np.float64)
    R = offset_rotation(yaw_deg, pitch_deg).T @ m[:3, :3]
    C = camera_center(m)
    return np.concatenate([R, (-R @ C)[:, None]], axis=1)


def moved(cam_from_world: np.ndarray, delta_world: np.ndarray) -> np.ndarray:
    """The same orientation, the centre moved by ``delta_world``."""
    m = np.asarray(cam_from_world, dtype=np.float64).copy()[:3]
    m[:, 3] -= m[:, :3] @ np.asarray(delta_world, dtype=np.float64)
    return m


def auto_offsets(basis_cam_from_world: np.ndarray, fov_deg: tuple[float, float] | None) -> tuple:
    """Yaw/pitch offsets that stay mostly inside the basis frusta: a forward-facing capture (parallel cameras) has no
    room to turn without holes at the frame's edge beyond a few percent of its field of view, a converging one has
    about as much as its cameras' own spread of orientations."""
    if fov_deg is None:
        return DEFAULT_OFFSETS_DEG
    basis = np.asarray(basis_cam_from_world, dtype=np.float64)
    R_mean = mean_rotation(basis[:, :3, :3])
    d = basis[:, 2, :3] @ R_mean.T  # viewing directions in the mean camera frame
    spread_yaw = float(np.degrees(np.abs(np.arctan2(d[:, 0], d[:, 2]))).max())
    spread_pitch = float(np.degrees(np.abs(np.arctan2(d[:, 1], d[:, 2]))).max())
    lo, hi = AUTO_RANGE_DEG
    yaw = float(np.clip(AUTO_FOV_FRACTION * fov_deg[0] + AUTO_SPREAD_FRACTION * spread_yaw, lo, hi))
    pitch = float(np.clip(AUTO_FOV_FRACTION * fov_deg[1] + AUTO_SPREAD_FRACTION * spread_pitch, lo, hi))
    yaw, pitch = round(yaw, 2), round(pitch, 2)
    return ((0.0, 0.0), (-yaw, 0.0), (yaw, 0.0), (0.0, -pitch), (0.0, pitch))


def field_of_view_deg(K: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """Horizontal and vertical field of view of a pinhole camera, degrees."""
    K = np.asarray(K, dtype=np.float64)
    return (
        float(np.degrees(2 * np.arctan(width / (2 * K[0, 0])))),
        float(np.degrees(2 * np.arctan(height / (2 * K[1, 1])))),
    )


def focus_depth(near: float, far: float, dt: float = 0.75) -> float:
    """LLFF's focus depth: a disparity-weighted mean of the depth bounds (``1 / ((1-dt)/near + dt/far)``)."""
    if not 0 < near < far:
        raise ValueError(f"need 0 < near < far, got {near}, {far}")
    return float(1.0 / ((1.0 - dt) / near + dt / far))


# ---------------------------------------------------------------- candidates


def _axis(lo: float, hi: float, n: int, margin: float, min_extent: float) -> np.ndarray:
    centre, half = (lo + hi) / 2, max(hi - lo, min_extent) / 2 * (1 + 2 * margin)
    if n <= 1:
        return np.array([centre])
    return np.linspace(centre - half, centre + half, n)


def make_candidates(
    basis_cam_from_world: np.ndarray,
    near: float,
    far: float,
    config: CandidateConfig | None = None,
    subject_world: np.ndarray | None = None,
    fov_deg: tuple[float, float] | None = None,
) -> CandidateSet:
    """Grid + semi-cylinder + orientation offsets around the basis views (see the module docstring).

    ``near``/``far`` are the scene's depth bounds (for the focus depth); ``subject_world`` overrides the point the arc
    turns around (default: the mean camera's centre plus the focus depth along its viewing direction); ``fov_deg``
    (the camera's horizontal and vertical field of view) sizes the automatic orientation offsets.
    """
    config = config or CandidateConfig()
    basis = np.asarray(basis_cam_from_world, dtype=np.float64)[:, :3]
    if len(basis) < 1:
        raise ValueError("no basis views")
    mean = mean_camera(basis)
    R_mw = mean[:, :3]
    local = positions_in_frame(mean, camera_center(basis))  # basis centres in the mean frame
    nx, ny = (int(v) for v in config.grid)
    if nx < 1 or ny < 1:
        raise ValueError(f"grid must be at least 1x1, got {config.grid}")
    gx = _axis(local[:, 0].min(), local[:, 0].max(), nx, config.margin, config.min_extent)
    gy = _axis(local[:, 1].min(), local[:, 1].max(), ny, config.margin, config.min_extent)
    steps = [np.diff(g).max() for g in (gx, gy) if len(g) > 1]
    step = float(max(steps)) if steps else float(config.min_extent)

    depth = focus_depth(near, far)
    if subject_world is None:
        subject_world = camera_center(mean) + depth * R_mw[2]
    subject_world = np.asarray(subject_world, dtype=np.float64)
    subject_local = positions_in_frame(mean, subject_world)

    offsets = config.offsets_deg if config.offsets_deg is not None else auto_offsets(basis, fov_deg)
    if config.orientation not in ("local", "mean"):
        raise ValueError(f"orientation must be 'local' or 'mean', got {config.orientation!r}")
    positions = np.array([[x, y, 0.0] for y in gy for x in gx])
    if config.orientation == "local" and len(basis) > 1:
        sigma = float(np.median(np.sort(np.linalg.norm(local[:, None] - local[None], axis=-1), axis=1)[:, 1]))
        centres_world = (positions - mean[:, 3]) @ R_mw  # R^T (p - t), row-wise
        base = local_rotations(basis, centres_world, max(0.5 * sigma, config.min_extent))
    else:
        base = np.broadcast_to(R_mw, (len(positions), 3, 3))
    poses, kinds, cells, yaws, pitches = [], [], [], [], []
    for j, y in enumerate(gy):
        for i, x in enumerate(gx):
            R_base = base[j * len(gx) + i]  # cam_from_world of the position's base orientation
            R_frame_from_base = R_mw @ R_base.T
            for yaw, pitch in offsets:
                poses.append(pose_at(mean, np.array([x, y, 0.0]), R_frame_from_base @ offset_rotation(yaw, pitch)))
                kinds.append(KIND_GRID)
                cells.append((j, i))
                yaws.append(yaw)
                pitches.append(pitch)

    na, nh = (int(v) for v in config.arc)
    angles = np.zeros(0)
    heights = np.zeros(0)
    if na > 0 and nh > 0:
        # the arc lies in the mean camera's x-z plane, around the subject, at the subject's distance from the mean
        # camera
        radius = float(np.linalg.norm(subject_local[[0, 2]]))
        rel = local - subject_local
        seen = np.degrees(np.arctan2(rel[:, 0], -rel[:, 2]))  # angle of each basis centre as seen from the subject
        if config.arc_span_deg is not None:
            span = float(config.arc_span_deg)
            centre = 0.0
        else:
            lo, hi = float(seen.min()), float(seen.max())
            span = max(hi - lo, 2.0) * (1 + 2 * config.margin)
            centre = (lo + hi) / 2
        span = min(span, 180.0)
        angles = np.linspace(centre - span / 2, centre + span / 2, na) if na > 1 else np.array([centre])
        heights = np.linspace(gy[0], gy[-1], nh) if nh > 1 else np.array([(gy[0] + gy[-1]) / 2])
        up_world = -R_mw[1]  # the mean camera's up
        for j, h in enumerate(heights):
            for i, a in enumerate(angles):
                r = np.radians(a)
                p_local = subject_local + radius * np.array([np.sin(r), 0.0, -np.cos(r)])
                p_local[1] = h
                center_world = R_mw.T @ (p_local - mean[:, 3])
                poses.append(look_at(center_world, subject_world, up=up_world))
                kinds.append(KIND_ARC)
                cells.append((j, i))
                yaws.append(a)
                pitches.append(0.0)

    return CandidateSet(
        np.stack(poses),
        np.array(kinds),
        np.array(cells, dtype=int),
        np.array(yaws, dtype=float),
        np.array(pitches, dtype=float),
        mean,
        gx,
        gy,
        angles,
        heights,
        depth,
        subject_world,
        step,
        {"offsets_deg": [list(o) for o in offsets]},
    )


def with_captured(candidates: CandidateSet, basis_cam_from_world: np.ndarray) -> CandidateSet:
    """The candidates plus the captured poses themselves (kind "basis"), so a move is judged against the captured
    views rendered the same way (same MPIs, resolution and blending), never against a photograph."""
    basis = np.asarray(basis_cam_from_world, dtype=np.float64)[:, :3]
    n = len(basis)
    return CandidateSet(
        np.concatenate([candidates.cam_from_world, basis]),
        np.concatenate([candidates.kind, np.array([KIND_BASIS] * n)]),
        np.concatenate([candidates.cell, -np.ones((n, 2), dtype=int)]),
        np.concatenate([candidates.yaw_deg, np.zeros(n)]),
        np.concatenate([candidates.pitch_deg, np.zeros(n)]),
        candidates.mean_cam_from_world,
        candidates.grid_x,
        candidates.grid_y,
        candidates.arc_angles_deg,
        candidates.arc_heights,
        candidates.focus_depth,
        candidates.subject_world,
        candidates.step,
        dict(candidates.extra, captured=n),
    )


def render_reach(near_depths: np.ndarray, focal_px: np.ndarray, planes: int) -> np.ndarray:
    """(V,) how far each captured camera's MPI renders faithfully, scene units: LLFF's prescriptive bound (Mildenhall
    et al. 2019) read the other way round. An MPI of D planes renders the views from which its nearest content moves
    at most D pixels, i.e. from within ``D * z_near / f`` of its camera (``near_depths`` = each view's near bound,
    ``focal_px`` = its focal length at the MPI's resolution)."""
    near = np.asarray(near_depths, dtype=np.float64)
    f = np.asarray(focal_px, dtype=np.float64)
    if near.shape != f.shape or (near <= 0).any() or (f <= 0).any() or planes < 1:
        raise ValueError(
            "render_reach needs positive near depths and focal lengths, one each per view, and planes >= 1"
        )
    return planes * near / f


def reach_ratio(cam_from_world: np.ndarray, basis_cam_from_world: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(N,) each pose's distance to a captured camera over that camera's reach, at the camera it is best placed for:
    <= 1 means some MPI renders the pose within LLFF's bound."""
    c = camera_center(np.asarray(cam_from_world, dtype=np.float64)).reshape(-1, 3)
    b = camera_center(np.asarray(basis_cam_from_world, dtype=np.float64)).reshape(-1, 3)
    d = np.linalg.norm(c[:, None] - b[None], axis=-1)
    return (d / np.asarray(reach, dtype=np.float64)[None]).min(axis=1)


def capture_extent(basis_cam_from_world: np.ndarray) -> float:
    """The capture's size: the largest side of the bounding box of the basis camera centres (scene units)."""
    c = camera_center(np.asarray(basis_cam_from_world, dtype=np.float64))
    return float(np.ptp(c, axis=0).max()) if len(c) > 1 else 0.0
