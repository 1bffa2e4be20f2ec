"""A synthetic forward-facing scene made of textured planes at known depths, with an exact renderer.

Tests and `vantage demo` use it: every pose and every depth is known, so reconstruction, view synthesis and
recommendation can be checked against the truth. The world is in the OpenCV convention (y down, z forward);
the basis cameras sit near the origin looking down +z at a subject about 3.5 m away.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from server.pipeline.geometry import look_at
from server.pipeline.scene import Bounds, Camera, Scene, View, write_scene

TEXTURE_PX_PER_M = 160.0


@dataclass
class TexturedPlane:
    """A bounded planar patch: ``origin + a * u_axis + b * v_axis`` for |a| <= half_u, |b| <= half_v
    (or a * a / half_u^2 + b * b / half_v^2 <= 1 when ``shape`` is "disc"), coloured by ``texture``."""

    name: str
    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    half_u: float
    half_v: float
    texture: np.ndarray  # (Hv, Wu, 3) uint8 over [-half_u, half_u] x [-half_v, half_v]
    shape: str = "rect"

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u_axis, self.v_axis)
        return n / np.linalg.norm(n)


@dataclass
class SyntheticWorld:
    planes: list[TexturedPlane]
    subject_point: np.ndarray  # centre of the main subject (world, metres)
    seed: int = 0
    background: tuple[int, int, int] = (70, 80, 95)
    meta: dict = field(default_factory=dict)

    def render(
        self,
        K: np.ndarray,
        cam_from_world: np.ndarray,
        width: int,
        height: int,
        return_points: bool = False,
        supersample: int = 1,
    ):
        """Exact rendering (nearest ray-plane hit, bilinear texture lookup) at pixel centres.

        Returns ``(rgb uint8 HxWx3, depth float32 HxW)`` where depth is the camera z (inf where nothing is hit),
        and also the world points (HxWx3) when ``return_points``. ``supersample`` s > 1 averages s x s samples per
        pixel, as a real sensor integrates over its pixel area (no texture aliasing); depth is then the nearest of them.
        """
        if supersample > 1:
            if return_points:
                raise ValueError("return_points needs supersample=1 (points are per pixel centre)")
            scale = np.diag([supersample, supersample, 1.0])
            rgb, depth = self.render(
                scale @ np.asarray(K, dtype=np.float64), cam_from_world, width * supersample, height * supersample
            )
            rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
            depth = depth.reshape(height, supersample, width, supersample).min(axis=(1, 3))
            return rgb, depth
        K = np.asarray(K, dtype=np.float64)
        m = np.asarray(cam_from_world, dtype=np.float64)
        R, t = m[:3, :3], m[:3, 3]
        center = -R.T @ t
        Kinv = np.linalg.inv(K)
        u = (np.arange(width, dtype=np.float64) + 0.5)[None, :]  # pixel centres
        v = (np.arange(height, dtype=np.float64) + 0.5)[:, None]
        # K^-1 [u, v, 1]: z = 1, so a ray's parameter is the camera depth
        rays_cam: np.ndarray = np.empty((height, width, 3))
        rays_cam[..., 0] = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
        rays_cam[..., 1] = Kinv[1, 1] * v + Kinv[1, 2] + 0.0 * u
        rays_cam[..., 2] = 1.0
        rays_cam = rays_cam.reshape(-1, 3)
        rays_world = np.empty(rays_cam.shape, dtype=np.float32)  # R^T applied to each ray, in float32 (fast)
        for k in range(3):
            rays_world[:, k] = R[0, k] * rays_cam[:, 0] + R[1, k] * rays_cam[:, 1] + R[2, k]
        best_s = np.full(len(rays_cam), np.inf, dtype=np.float32)
        rgb = np.empty((len(rays_cam), 3), dtype=np.float32)
        rgb[:] = self.background
        for plane in self.planes:
            n = plane.normal
            denom = rays_world @ n.astype(np.float32)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                s = np.float32((plane.origin - center) @ n) / denom  # ray parameter = camera z of the hit (ray z = 1)
            hit = np.isfinite(s) & (s > 1e-6) & (s < best_s)
            if not hit.any():
                continue
            idx = np.nonzero(hit)[0]
            p = rays_world[idx].astype(np.float64) * s[idx, None].astype(np.float64) + (center - plane.origin)
            a, b = p @ plane.u_axis, p @ plane.v_axis
            if plane.shape == "disc":
                inside = (a / plane.half_u) ** 2 + (b / plane.half_v) ** 2 <= 1.0
            else:
                inside = (np.abs(a) <= plane.half_u) & (np.abs(b) <= plane.half_v)
            if not inside.any():  # the plane's extension is hit but the patch itself is not in view
                continue
            idx, a, b = idx[inside], a[inside], b[inside]
            best_s[idx] = s[idx]  # (float32 depth; hit points below are recomputed in float64)
            rgb[idx] = _sample(plane, a, b)
        depth = best_s.reshape(height, width).astype(np.float32)
        image = np.clip(rgb, 0, 255).round().astype(np.uint8).reshape(height, width, 3)
        if return_points:
            points = center + (rays_cam @ R) * best_s[:, None].astype(np.float64)
            return image, depth, points.reshape(height, width, 3)
        return image, depth


def _sample(plane: TexturedPlane, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup at plane coordinates (metres), with OpenCV's remap (edges clamped)."""
    h, w = plane.texture.shape[:2]
    x = ((a + plane.half_u) * (w / (2 * plane.half_u)) - 0.5).astype(np.float32)
    y = ((b + plane.half_v) * (h / (2 * plane.half_v)) - 0.5).astype(np.float32)
    n, cols = len(x), 1024  # remap wants 2-D maps of fewer than 32767 rows and columns
    pad = (-n) % cols
    x, y = np.pad(x, (0, pad)).reshape(-1, cols), np.pad(y, (0, pad)).reshape(-1, cols)
    out = cv2.remap(plane.texture, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = out.reshape(-1, 3)[:n].astype(np.float32)
    return out


# ---------------------------------------------------------------- procedural textures


def _noise(rng: np.random.Generator, h: int, w: int, octaves: int = 5) -> np.ndarray:
    """Multi-octave value noise in [0, 1] (rich at every scale, so SIFT finds features and stereo can match)."""
    out = np.zeros((h, w), np.float32)
    total = 0.0
    for o in range(octaves):
        cells = 4 * 2**o
        grid = rng.random((max(2, h * cells // max(h, w)) + 1, cells + 1)).astype(np.float32)
        out += cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC) * (0.6**o)
        total += 0.6**o
    out /= total
    return np.clip((out - out.min()) / (np.ptp(out) + 1e-6), 0, 1)


def _texture(
    rng: np.random.Generator,
    size_m: tuple[float, float],
    palette: list[tuple[int, int, int]],
    blobs: int = 40,
    px_per_m: float = TEXTURE_PX_PER_M,
) -> np.ndarray:
    """Colour noise mapped through a palette, with random discs and strokes on top."""
    w = max(16, int(size_m[0] * px_per_m))
    h = max(16, int(size_m[1] * px_per_m))
    n = _noise(rng, h, w)
    pal = np.asarray(palette, np.float32)
    pos = n * (len(pal) - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, len(pal) - 1)
    f = (pos - lo)[..., None]
    tex = pal[lo] * (1 - f) + pal[hi] * f
    detail = _noise(rng, h, w, octaves=7)[..., None]
    tex = tex * (0.75 + 0.5 * detail)
    tex = np.clip(tex, 0, 255).astype(np.uint8)
    for _ in range(blobs):  # small marks in the palette's colours: features for SIFT without visual clutter
        colour = tuple(int(c) for c in np.clip(pal[rng.integers(len(pal))] * rng.uniform(0.5, 1.4), 0, 255))
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        if rng.random() < 0.75:
            cv2.circle(tex, centre, int(rng.integers(2, max(3, int(0.12 * px_per_m)))), colour, -1, cv2.LINE_AA)
        else:
            end = (centre[0] + int(rng.integers(-40, 41)), centre[1] + int(rng.integers(-40, 41)))
            cv2.line(tex, centre, end, colour, int(rng.integers(1, 3)), cv2.LINE_AA)
    return tex


def _flower_texture(rng: np.random.Generator, size_px: int = 480) -> np.ndarray:
    """The subject: a bright sunflower-like disc with petals and a seeded centre."""
    tex = np.zeros((size_px, size_px, 3), np.uint8)
    c = size_px // 2
    yy, xx = np.mgrid[:size_px, :size_px] - c
    angle = np.arctan2(yy, xx)
    radius = np.hypot(xx, yy) / c
    petals = 0.75 + 0.2 * np.cos(14 * angle)
    petal_mask = radius < petals
    noise = _noise(rng, size_px, size_px, octaves=6)
    tex[petal_mask] = np.stack([235 + 20 * noise, 170 + 60 * noise, 30 + 40 * noise], -1)[petal_mask].astype(np.uint8)
    centre = radius < 0.32
    seeds = np.sin(40 * radius) * np.sin(13 * angle) > 0
    tex[centre] = np.where(seeds[centre, None], [110, 60, 20], [60, 35, 10]).astype(np.uint8)
    tex[~petal_mask] = (np.stack([60, 120, 50], -1) * (0.6 + 0.6 * noise[..., None]))[~petal_mask].astype(np.uint8)
    return tex


@functools.lru_cache(maxsize=4)
def make_world(seed: int = 0) -> SyntheticWorld:
    """The demo world (cached: treat it as read-only): a backdrop, a ground plane, a slanted wall, a few objects and a
    flower subject."""
    rng = np.random.default_rng(seed)
    x, y, z = np.eye(3)
    planes = []

    def plane(name, origin, u, v, size, palette, shape="rect", texture=None, blobs=40, px_per_m=TEXTURE_PX_PER_M):
        tex = texture if texture is not None else _texture(rng, size, palette, blobs, px_per_m)
        planes.append(
            TexturedPlane(
                name,
                np.asarray(origin, float),
                np.asarray(u, float),
                np.asarray(v, float),
                size[0] / 2,
                size[1] / 2,
                tex,
                shape,
            )
        )

    sky = [(40, 70, 140), (90, 130, 190), (170, 200, 230), (235, 240, 250)]
    foliage = [(20, 50, 20), (40, 90, 35), (90, 140, 60), (150, 170, 90)]
    soil = [(60, 45, 30), (100, 80, 50), (140, 120, 80), (90, 110, 60)]
    stone = [(80, 80, 85), (130, 125, 120), (180, 175, 165), (110, 100, 95)]
    warm = [(120, 30, 40), (200, 80, 60), (240, 170, 90), (90, 40, 80)]
    plane("backdrop", (0, -1.0, 9.0), x, y, (18.0, 10.0), sky + foliage[:2], blobs=1500, px_per_m=64)
    plane("ground", (0, 1.2, 5.5), x, z, (18.0, 9.0), soil, blobs=1500, px_per_m=100)
    wall_u = np.array([math.cos(math.radians(35)), 0, -math.sin(math.radians(35))])
    plane("slanted_wall", (2.6, 0.0, 5.5), wall_u, y, (2.4, 2.4), stone, blobs=200)
    plane("bush", (-1.6, 0.5, 4.6), x, y, (1.6, 1.4), foliage, shape="disc", blobs=150)
    plane("box", (0.9, 0.75, 2.8), x, y, (0.5, 0.9), warm, blobs=60)
    plane("flower", (-0.25, -0.15, 3.5), x, y, (0.9, 0.9), [], shape="disc", texture=_flower_texture(rng))
    plane("stem", (-0.25, 0.7, 3.52), x, y, (0.06, 0.9), foliage[:2], blobs=4)
    return SyntheticWorld(planes, np.array([-0.25, -0.15, 3.5]), seed)


def backproject(K: np.ndarray, cam_from_world: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points (N, 3) at pixel coordinates (u, v) with camera depths z."""
    m = np.asarray(cam_from_world, dtype=np.float64)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).astype(np.float64)
    p_cam = (pix @ np.linalg.inv(K).T) * np.asarray(z, dtype=np.float64)[:, None]
    return (p_cam - m[:3, 3]) @ m[:3, :3]


def default_K(width: int, height: int) -> np.ndarray:
    """A phone-like pinhole camera (about 58 degrees horizontal field of view)."""
    f = 0.9 * width
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def grid_shape(n_views: int, aspect: float = 0.75) -> tuple[int, int]:
    """(rows, cols) for n views: a full rectangle of about the given rows/cols aspect when n has one (36 -> 6 x 6,
    24 -> 4 x 6), else the nearest grid with a part-filled last row (a part-filled row extrapolates badly)."""
    pairs = [(r, n_views // r) for r in range(1, n_views + 1) if n_views % r == 0 and r <= n_views // r]
    r, c = min(pairs, key=lambda rc: abs(math.log(rc[0] / rc[1]) - math.log(aspect)))
    if r / c >= aspect / 2:
        return r, c
    rows = max(1, round(math.sqrt(n_views * aspect)))
    return rows, math.ceil(n_views / rows)


def basis_poses(
    world: SyntheticWorld,
    n_views: int = 36,
    side_m: float = 0.8,
    aspect: float = 0.75,
    jitter_m: float = 0.0,
    seed: int = 0,
    capture_center=(0.0, 0.0, 0.0),
) -> list[np.ndarray]:
    """Basis cameras on a rows x cols grid on the plane z = 0 (centred on ``capture_center``), serpentine order,
    each looking at the subject: the capture plan of DESIGN.md."""
    rows, cols = grid_shape(n_views, aspect)
    rng = np.random.default_rng(seed)
    poses: list[np.ndarray] = []
    for r in range(rows):
        order = range(cols) if r % 2 == 0 else reversed(range(cols))
        for c in order:
            if len(poses) == n_views:
                break
            cx = (c / max(cols - 1, 1) - 0.5) * side_m
            cy = (r / max(rows - 1, 1) - 0.5) * side_m * aspect
            centre = (
                np.array([cx, cy, 0.0])
                + np.asarray(capture_center, float)
                + rng.normal(0, jitter_m, 3) * (jitter_m > 0)
            )
            poses.append(look_at(centre, world.subject_point))
    return poses


def make_scene(
    folder,
    seed: int = 0,
    n_views: int = 36,
    width: int = 480,
    height: int = 360,
    side_m: float = 0.8,
    points: int = 4000,
    supersample: int = 2,
    capture_center=(0.0, 0.0, 0.0),
    cam_from_worlds: list[np.ndarray] | None = None,
) -> Scene:
    """Render basis views of ``make_world(seed)`` into ``folder/images`` and write ``folder/scene.json``
    with the exact poses, intrinsics and depth bounds (and sparse points sampled from the true depth).
    ``cam_from_worlds`` replaces the capture grid with given basis poses."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    world = make_world(seed)
    K = default_K(width, height)
    rng = np.random.default_rng(seed + 1)
    views: list[View] = []
    samples: list[np.ndarray] = []
    view_bounds: list[Bounds] = []
    poses = (
        cam_from_worlds
        if cam_from_worlds is not None
        else basis_poses(world, n_views, side_m, capture_center=capture_center)
    )
    n_views = len(poses)
    for i, cam_from_world in enumerate(poses):
        rgb, depth = world.render(K, cam_from_world, width, height, supersample=supersample)
        name = f"images/view_{i:03d}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        finite = np.isfinite(depth)
        bounds = Bounds(float(depth[finite].min()) * 0.95, float(depth[finite].max()) * 1.05)
        views.append(View(name, Camera(K.copy(), width, height), cam_from_world, bounds))
        view_bounds.append(bounds)
        rows, cols = np.nonzero(finite)
        pick = rng.choice(len(rows), size=max(1, points // n_views), replace=False)
        samples.append(
            backproject(K, cam_from_world, cols[pick] + 0.5, rows[pick] + 0.5, depth[rows[pick], cols[pick]])
        )
    scene = Scene(
        views,
        units="metric",
        source="synthetic",
        bounds=Bounds(min(b.near for b in view_bounds), max(b.far for b in view_bounds)),
        root=folder,
        points_world=np.concatenate(samples),
        extra={"synthetic": {"seed": seed, "subject_point": world.subject_point.tolist(), "supersample": supersample}},
    )
    write_scene(scene, folder)
    return scene
