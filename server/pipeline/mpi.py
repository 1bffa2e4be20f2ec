"""Multi-plane images (MPIs) built from geometry: plane sweeps, photo-consistency and soft visibility.

One MPI per basis view: D fronto-parallel RGBA planes, uniform in disparity between the view's depth bounds (plane 0 is
the farthest, so index order is back-to-front compositing order). The thesis used LLFF's pretrained 3D CNN for this;
no such weights can be had here, so Vantage follows the classical line of Soft3D (Penner & Zhang 2017):

1. **Plane sweep** (at a reduced "cost" resolution, ~256 px wide): the k nearest views are warped onto every plane of
   the reference view by the plane homography; the per-plane cost is the truncated colour difference to the reference,
   averaged over a box window, and aggregated over the *best half* of the neighbours (robust to occlusion in the
   others).
2. **Soft depth**: each pixel's costs are divided by their mean over the planes (scale-free: a flat, textureless cost
   stays uncertain, a sharp minimum becomes confident), then ``p_d = softmax(-cost_d / T)``; the alphas
   ``alpha_d = p_d / sum_{d' <= d} p_d'`` (back to front) make the "over" composite at the reference pose weigh plane
   d by exactly ``p_d``.
3. **Visibility-aware colour**: where the reference sees a plane (its transmittance there is not small) the plane takes
   the reference's own full-resolution colour; where it does not, the colour of the neighbours that see the plane
   point, each weighted by a soft test of the point's disparity against that neighbour's own depth map from step 2.
   So planes hidden from the reference (revealed at novel poses) take colour from the views that see them.
4. **Hidden layers**: where a plane is hidden from the reference, its alpha comes from the agreement of the neighbours
   that see it (a second, visibility-weighted sweep) instead of the reference's (meaningless) match there.

**Working resolution.** MPIs are built at the resolution the renderings need, not the photos': ``MPIParams.max_side``
caps the long side (the recommender's rule, ``working_max_side``: ``DEFAULT_MPI_SIZE`` = 640 px, or 1.25x the long side
of the largest rendering the job makes when that is more); the photos are resized once (area filter) and K scaled with
them. The plane sweep runs at a fixed pixel count (``cost_width``), so a phone's 1080x1920 frames cost what a 504x378
LLFF image does. ``max_side = 0`` keeps the photos' own resolution.

**Bounded memory.** MPIs are cached on disk as uint8 RGBA ``.npy`` files in ``<cache>/mpi-<key>/``, keyed on the images'
bytes, poses, intrinsics, bounds and parameters. A cached set is streamed: an MPI (and its downsampled levels) is read
on first use into a ``budget.ByteLRU`` with a byte budget (``MPISet.set_memory_budget``), so memory does not grow with
the number of views. During the build only the small cost-resolution images and one view's planes are in memory (the
depth distributions of pass 1 wait on disk for pass 2).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from server.errors import SceneError, VantageError
from server.pipeline.budget import ByteLRU
from server.pipeline.config import MPIParams  # noqa: F401  (the tree's node, re-exported: mpi.MPIParams)
from server.pipeline.geometry import camera_center, scale_intrinsics, viewing_direction
from server.pipeline.homography import (
    _shift,
    corner_w,
    plane_homographies,
    resolve_device,
    use_torch_warps,
    warp_cv2,
    warp_torch,
)
from server.pipeline.scene import Scene
from server.pipeline.threads import step_threads

ALGORITHM = "vantage-planesweep/1"
CACHE_DIRNAME = ".vantage-cache"
KEEP_CACHES = 3  # newest MPI sets kept per cache folder
DEFAULT_MPI_SIZE = 640  # px, long side of the recommender's MPIs (candidates render at 256 px wide)
RENDER_MARGIN = 1.25  # the MPIs' long side is at least this many times the largest rendering's
DEFAULT_LRU_BYTES = 512 * 2**20  # in-memory MPIs of a cached set until set_memory_budget says otherwise


def working_max_side(photo_long_side: int, render_long_side: int, mpi_size: int | None = DEFAULT_MPI_SIZE) -> int:
    """The long side MPIs are built at for a job: ``mpi_size`` (default 640 px), raised to ``RENDER_MARGIN`` times the
    largest rendering the job makes, never above the photos' own; 0 (or ``mpi_size`` 0) means the photos' resolution."""
    if mpi_size is not None and mpi_size < 0:
        raise VantageError(f"--mpi-size must be 0 (full resolution) or a number of pixels, got {mpi_size}")
    if mpi_size == 0:
        return 0
    side = max(int(mpi_size or DEFAULT_MPI_SIZE), int(math.ceil(RENDER_MARGIN * render_long_side)))
    return 0 if side >= photo_long_side else side


def working_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(w, h) of a ``width x height`` photo with its long side reduced to ``max_side`` (0: unchanged)."""
    long_side = max(width, height)
    if max_side <= 0 or long_side <= max_side:
        return int(width), int(height)
    s = max_side / long_side
    return max(8, int(round(width * s))), max(8, int(round(height * s)))


def expected_depth(rgba: np.ndarray, plane_depths: np.ndarray) -> np.ndarray:
    """(H, W) depth of an MPI (D, H, W, 4), plane 0 farthest, from its own camera: the harmonic mean of the plane
    depths weighted by how much each plane shows through the nearer ones (disparity averages; depth would let a
    far plane's small weight pull a near surface back)."""
    alpha = np.asarray(rgba[..., 3], dtype=np.float32) / 255.0
    through = np.ones(alpha.shape[1:], np.float32)
    disparity = np.zeros(alpha.shape[1:], np.float32)
    total = np.zeros(alpha.shape[1:], np.float32)
    for k in range(len(alpha) - 1, -1, -1):  # front to back
        w = alpha[k] * through
        disparity += w / np.float32(plane_depths[k])
        total += w
        through *= 1.0 - alpha[k]
    return total / np.maximum(disparity, 1e-12)


def depth_samples(mpis: MPISet, samples: int = 80) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per MPI, its depth map on a grid of about ``samples`` points along the long side (every ``step``-th pixel,
    from the middle of each step) and the K of that grid: (K, depth) pairs, read without keeping the planes."""
    out = []
    for i in range(len(mpis)):
        w, h = mpis.size(i)
        step = max(1, int(round(max(w, h) / samples)))
        first = step // 2
        rgba = mpis.rgba.source(i) if isinstance(mpis.rgba, MPIPlanes) else mpis.rgba[i]
        depth = expected_depth(np.asarray(rgba[:, first::step, first::step]), mpis.depths[i])
        shift = first + 0.5 - step / 2  # sample j's centre is pixel step * j + first + 0.5 of the MPI
        K = np.array(mpis.K[i], dtype=np.float64)
        K[:2] = K[:2] / step
        K[0, 2] -= shift / step
        K[1, 2] -= shift / step
        out.append((K, depth))
    return out


def mpi_bytes(width: int, height: int, planes: int) -> int:
    """Bytes of one uint8 RGBA MPI."""
    return int(width) * int(height) * int(planes) * 4


def level_factor(mpi_width: int, width: int) -> int:
    """The integer downsampling of an MPI (``MPISet.level``) a rendering ``width`` pixels wide uses: the largest that
    keeps the MPI at least ~90% of the requested width."""
    return max(1, int(mpi_width / (0.9 * width)))


@dataclass
class MPISet:
    """Per basis view: ``rgba[i]`` (D, H, W, 4) uint8 straight (non-premultiplied) colour and alpha, plane 0 farthest;
    ``depths[i]`` (D,) plane depths back to front; ``K[i]``; ``cam_from_world[i]`` 3x4."""

    rgba: list[np.ndarray] | MPIPlanes  # a cached set reads its planes on first use
    depths: np.ndarray  # (V, D)
    K: np.ndarray  # (V, 3, 3)
    cam_from_world: np.ndarray  # (V, 3, 4)
    names: list[str]
    params: dict
    key: str = ""
    cache_path: Path | None = None
    build_seconds: float = 0.0
    from_cache: bool = False
    _levels: dict | ByteLRU = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.rgba)

    @property
    def planes(self) -> int:
        return int(self.depths.shape[1])

    def size(self, i: int) -> tuple[int, int]:
        """(width, height) of MPI ``i`` (without loading a streamed one)."""
        shape = self.rgba.shape(i) if isinstance(self.rgba, MPIPlanes) else self.rgba[i].shape
        return int(shape[2]), int(shape[1])

    def nbytes(self, i: int = 0) -> int:
        w, h = self.size(i)
        return mpi_bytes(w, h, self.planes)

    def set_memory_budget(self, max_bytes: int) -> None:
        """Bound the bytes of MPIs (and their levels) a streamed set holds in memory."""
        if isinstance(self.rgba, MPIPlanes):
            self.rgba.memory.max_bytes = int(max_bytes)

    def memory_stats(self) -> dict | None:
        return self.rgba.memory.stats() if isinstance(self.rgba, MPIPlanes) else None

    @property
    def centers(self) -> np.ndarray:
        return camera_center(self.cam_from_world)

    @property
    def directions(self) -> np.ndarray:
        return viewing_direction(self.cam_from_world)

    def level(self, i: int, factor: int) -> tuple[np.ndarray, np.ndarray]:
        """MPI ``i`` downsampled by an integer ``factor`` (premultiplied area filter) and its K; cached in memory."""
        if factor <= 1:
            return self.rgba[i], self.K[i]
        cached = self._levels.get((i, factor))
        if cached is not None:
            return cached
        # a streamed set reads the source without keeping it: the renderings need the level, and full-size MPIs
        # pushing the levels out of the LRU made every pass recompute them (time superlinear in the views)
        rgba = self.rgba.source(i) if isinstance(self.rgba, MPIPlanes) else np.asarray(self.rgba[i])
        D, H, W, _ = rgba.shape
        w, h = max(1, W // factor), max(1, H // factor)
        out = np.empty((D, h, w, 4), np.uint8)
        for d in range(D):
            f = rgba[d].astype(np.float32)
            f[..., :3] *= f[..., 3:4] / 255.0
            s = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)
            a = s[..., 3:4]
            s[..., :3] = np.where(
                a > 0.5,
                s[..., :3] * 255.0 / np.maximum(a, 1e-6),
                cv2.resize(rgba[d, ..., :3], (w, h), interpolation=cv2.INTER_AREA),
            )
            out[d] = np.clip(s + 0.5, 0, 255).astype(np.uint8)
        K = scale_intrinsics(self.K[i], w / W, h / H)
        self._levels[(i, factor)] = (out, K)
        return out, K


class MPIPlanes:
    """The sequence of a cached set's MPIs, each read from its ``.npy`` file on first use into a ``ByteLRU`` that it
    shares with the set's downsampled levels: only the recently used ones are in memory."""

    def __init__(self, paths: list[Path], memory: ByteLRU):
        self.paths = [Path(p) for p in paths]
        self.memory = memory
        self._shapes = []
        for p in self.paths:  # the header only: a memory map touches no data
            mapped = np.load(p, mmap_mode="r")
            self._shapes.append(tuple(mapped.shape))
            del mapped

    def shape(self, i: int) -> tuple:
        return tuple(self._shapes[i])

    def __len__(self) -> int:
        return len(self.paths)

    def source(self, i: int) -> np.ndarray:
        """MPI ``i`` from memory when it is there, else memory-mapped from its file (not kept in the LRU)."""
        value = self.memory.get(("planes", int(i)))
        return value if value is not None else np.load(self.paths[int(i)], mmap_mode="r")

    def __getitem__(self, i: int) -> np.ndarray:
        i = int(i)
        key = ("planes", i)
        value = self.memory.get(key)
        if value is None:
            value = np.load(self.paths[i])
            value.flags.writeable = False
            self.memory[key] = value
        return value

    def __iter__(self):
        return (self[i] for i in range(len(self)))


# ---------------------------------------------------------------- public entry point


def build_mpis(
    scene: Scene,
    planes: int | None = None,
    neighbors: int | None = None,
    device=None,
    cache_dir=None,
    progress: Callable[[float], None] | None = None,
    use_cache: bool = True,
    params: MPIParams | None = None,
    max_side: int | None = None,
    images: list | None = None,
    keep: int | None = KEEP_CACHES,
) -> MPISet:
    """One MPI per view of ``scene`` (cached on disk; rebuilt only when images, poses, intrinsics, bounds or
    parameters change). ``params`` (default ``MPIParams()``) says how; ``planes``, ``neighbors`` and ``max_side``,
    when given, override its fields. ``cache_dir`` defaults to ``SCENE_DIR/.vantage-cache`` (or a user cache folder
    when the scene folder is read-only); ``use_cache=False`` builds in memory only. ``progress(fraction)`` is called
    as views finish. ``images`` may give the photos already loaded (at full or working size) so they are decoded
    once; ``keep`` MPI sets stay per cache folder (None: all, a size-capped cache evicts them)."""
    if len(scene.views) < 2:
        raise SceneError("an MPI needs at least 2 posed views; capture more basis views")
    params = params or MPIParams()
    params = dataclasses.replace(
        params,
        planes=int(params.planes if planes is None else planes),
        neighbors=int(params.neighbors if neighbors is None else neighbors),
        max_side=params.max_side if max_side is None else max(0, int(max_side)),
    )
    if params.planes < 2:
        raise VantageError(f"planes must be at least 2, got {params.planes}")
    for i in range(len(scene.views)):
        scene.view_bounds(i)  # raises a SceneError without bounds
    key = scene_key(scene, params)
    folder = None
    if use_cache:
        folder = _cache_folder(scene, cache_dir) / f"mpi-{key[:20]}"
        cached = load_mpis(folder, key)
        if cached is not None:
            if progress:
                progress(1.0)
            return cached
    t0 = time.perf_counter()
    device = resolve_device(device)
    with cpu_threads(device):
        mpis = _build(scene, params, device, progress, folder, key, images=images, keep=keep)
    mpis.build_seconds = time.perf_counter() - t0
    return mpis


@contextlib.contextmanager
def cpu_threads(device: torch.device):
    """torch's CPU thread count for a heavy step (``threads.step_threads``), restored afterwards."""
    if torch.device(device).type != "cpu":
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(step_threads())
    try:
        yield
    finally:
        torch.set_num_threads(before)


def scene_key(scene: Scene, params: MPIParams) -> str:
    """Hash of everything the MPIs depend on: image bytes, poses, intrinsics, bounds, parameters, algorithm."""
    h = hashlib.sha256()
    h.update(json.dumps({"algorithm": ALGORITHM, "params": params.to_json()}, sort_keys=True).encode())
    for i, view in enumerate(scene.views):
        b = scene.view_bounds(i)
        item = {
            "name": view.name,
            "w": view.camera.width,
            "h": view.camera.height,
            "K": (np.round(np.asarray(view.camera.K, float), 9) + 0.0).tolist(),  # no -0.0
            "pose": (np.round(np.asarray(view.cam_from_world, float)[:3], 9) + 0.0).tolist(),
            "bounds": [round(b.near, 9), round(b.far, 9)],
        }
        if view.camera.distortion:  # the photos are undistorted before the sweep (pinhole scenes keep their keys)
            item["distortion"] = view.camera.distortion
        h.update(json.dumps(item).encode())
        path = scene.image_path(i)
        try:
            h.update(hashlib.sha1(path.read_bytes()).digest())
        except OSError:
            raise SceneError(f"image {path} cannot be read") from None
    return h.hexdigest()


def plane_depths(near: float, far: float, planes: int) -> np.ndarray:
    """Depths of ``planes`` planes uniform in disparity, farthest first."""
    disp = np.linspace(1.0 / far, 1.0 / near, planes)
    return 1.0 / disp


def pose_distances(
    centers_a: np.ndarray, dirs_a: np.ndarray, centers_b: np.ndarray, dirs_b: np.ndarray, depth_scale: float
) -> np.ndarray:
    """(Na, Nb) dissimilarity of poses: centre distance plus the viewing-angle difference times half the scene depth
    (how far a point at that depth appears to move)."""
    dc = np.linalg.norm(centers_a[:, None] - centers_b[None], axis=-1)
    cos = np.clip(np.einsum("ik,jk->ij", dirs_a, dirs_b), -1.0, 1.0)
    return dc + 0.5 * depth_scale * np.arccos(cos)


def nearest_views(scene_centers: np.ndarray, scene_dirs: np.ndarray, depth_scale: float, k: int) -> np.ndarray:
    """(V, k) indices of each view's k nearest other views."""
    dist = pose_distances(scene_centers, scene_dirs, scene_centers, scene_dirs, depth_scale)
    np.fill_diagonal(dist, np.inf)
    k = min(k, len(scene_centers) - 1)
    return np.argsort(dist, axis=1, kind="stable")[:, :k]


# ---------------------------------------------------------------- cache


def _cache_folder(scene: Scene, cache_dir) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    folder = Path(scene.root) / CACHE_DIRNAME
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if os.access(folder, os.W_OK):
            return folder
    except OSError:
        pass
    from server.pipeline.cache import cache_root

    return cache_root() / "scenes" / hashlib.sha1(str(Path(scene.root).resolve()).encode()).hexdigest()[:12]


def load_mpis(folder: Path, key: str) -> MPISet | None:
    """The MPIs cached in ``folder`` (memory-mapped) if they were built for ``key``; None otherwise."""
    meta_file = Path(folder) / "meta.json"
    if not meta_file.is_file():
        return None
    try:
        meta = json.loads(meta_file.read_text())
        if meta.get("key") != key or meta.get("algorithm") != ALGORITHM:
            return None
        rgba = MPIPlanes(
            [Path(folder) / f"view-{i:04d}.npy" for i in range(len(meta["names"]))], ByteLRU(DEFAULT_LRU_BYTES)
        )
        os.utime(folder)  # last used: the size-capped cache evicts the least recently used sets first
    except (OSError, ValueError, KeyError):
        return None
    return MPISet(
        rgba,
        np.asarray(meta["depths"]),
        np.asarray(meta["K"]),
        np.asarray(meta["cam_from_world"]),
        list(meta["names"]),
        meta["params"],
        key,
        Path(folder),
        meta.get("build_seconds", 0.0),
        True,
        _levels=rgba.memory,
    )


def _finish_cache(tmp: Path, folder: Path, mpis: MPISet, keep: int | None = KEEP_CACHES) -> MPISet:
    meta = {
        "format": "vantage.mpi/1",
        "algorithm": ALGORITHM,
        "key": mpis.key,
        "names": mpis.names,
        "depths": mpis.depths.tolist(),
        "K": mpis.K.tolist(),
        "cam_from_world": mpis.cam_from_world.tolist(),
        "params": mpis.params,
        "build_seconds": mpis.build_seconds,
    }
    (tmp / "meta.json").write_text(json.dumps(meta))
    try:
        os.replace(tmp, folder)
    except OSError:  # another process finished first: use theirs
        shutil.rmtree(tmp, ignore_errors=True)
    loaded = load_mpis(folder, mpis.key)
    if loaded is not None:
        loaded.from_cache = False  # built just now
    if keep is not None:  # keep the newest few MPI sets of this folder
        siblings = sorted(
            (p for p in folder.parent.glob("mpi-*") if p.is_dir() and p != folder),
            key=lambda p: p.stat().st_mtime,
            reverse=True,
        )
        for old in siblings[keep - 1 :]:
            shutil.rmtree(old, ignore_errors=True)
    return loaded if loaded is not None else mpis


# ---------------------------------------------------------------- the build


def _resize(image: np.ndarray, w: int, h: int) -> np.ndarray:
    if image.shape[1] == w and image.shape[0] == h:
        return image
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)


def _warp_planes(src: np.ndarray | torch.Tensor, H: np.ndarray, w: int, h: int, device: torch.device) -> torch.Tensor:
    """(D, h, w, C) float32 tensor: ``src`` (H, W, C) sampled through each of the homographies (dst -> src)."""
    if use_torch_warps(device):
        s = torch.as_tensor(src, device=device).permute(2, 0, 1)[None]
        s = s.expand(len(H), -1, -1, -1)
        out = warp_torch(s, torch.as_tensor(H, device=device), w, h)
        return out.permute(0, 2, 3, 1)
    src = np.ascontiguousarray(src, dtype=np.float32)
    warped = np.empty((len(H), h, w, src.shape[2]), np.float32)
    for d, Hd in enumerate(H):
        warped[d] = warp_cv2(src, Hd, w, h)
    return torch.from_numpy(warped)


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Box mean over a k x k window of (N, h, w), zero-padded at the borders (pair with a box of the valid mask)."""
    if k <= 1:
        return x
    return F.avg_pool2d(x[:, None], k, stride=1, padding=k // 2, count_include_pad=True)[:, 0]


def _cumsum_back(p: torch.Tensor) -> torch.Tensor:
    """Sum over planes at or behind each plane (plane 0 is the farthest): (D, ...) -> (D, ...)."""
    return torch.cumsum(p, dim=0)


def alphas_from_distribution(p: torch.Tensor) -> torch.Tensor:
    """Per-plane alphas whose back-to-front "over" composite weighs plane d by ``p_d`` (p sums to 1 over dim 0)."""
    return (p / _cumsum_back(p).clamp_min(1e-12)).clamp(0.0, 1.0)


def _sweep_cost(ref: torch.Tensor, warped: torch.Tensor, params: MPIParams) -> torch.Tensor:
    """Windowed truncated colour difference (D, h, w) of warped neighbour planes (D, h, w, 4: rgb + valid) to ref."""
    valid = (warped[..., 3] > 0.999).float()
    diff = (warped[..., :3] - ref[None]).abs().mean(-1).clamp_max(params.truncation)
    num = _box(diff * valid, params.window)
    den = _box(valid, params.window)
    cost = num / den.clamp_min(1e-6)
    return torch.where(den > 0.5, cost, torch.full_like(cost, params.truncation))


_MEAN3 = np.full((1, 3), 1.0 / 3.0, np.float32)


def _sweep_cost_cv2(ref: np.ndarray, src: np.ndarray, Hs: np.ndarray, params: MPIParams) -> np.ndarray:
    """CPU version of :func:`_sweep_cost`, one OpenCV pass per plane (NaN borders mark samples outside ``src``);
    the out-of-view samples cost the truncation value."""
    h, w = ref.shape[:2]
    out = np.empty((len(Hs), h, w), np.float32)
    nan4 = (np.nan,) * 4
    for d, H in enumerate(Hs):
        warped = cv2.warpPerspective(
            src,
            _shift(H),
            (w, h),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=nan4,
        )
        if not np.all(corner_w(H, w, h) > 0):
            warped = warp_cv2(src, H, w, h)  # some rays miss: the masked (slow) path
            warped[np.all(warped == 0, axis=-1)] = np.nan
        diff = cv2.transform(cv2.absdiff(warped, ref), _MEAN3)
        cv2.patchNaNs(diff, params.truncation)
        np.minimum(diff, params.truncation, out=diff)
        out[d] = cv2.blur(diff, (params.window, params.window), borderType=cv2.BORDER_REFLECT)
    return out


def _guided(guide: np.ndarray, cost: torch.Tensor, radius: int, eps: float) -> torch.Tensor:
    """Edge-aware smoothing of each plane's cost with the reference image as guide (He et al.'s guided filter), so
    the cost of a foreground edge does not bleed onto the background next to it (no "foreground fattening")."""
    gf = cv2.ximgproc.createGuidedFilter(np.ascontiguousarray(guide, dtype=np.float32), radius, eps)
    c = cost.cpu().numpy()
    out = np.empty_like(c)
    for d in range(len(c)):  # (one plane a call: 2x faster than one (h, w, D) call, measured)
        out[d] = gf.filter(c[d])
    return torch.from_numpy(out).to(cost.device)


def _robust_aggregate(costs: torch.Tensor) -> torch.Tensor:
    """Mean of the best half of the neighbours' costs (N, D, h, w) -> (D, h, w): occluded neighbours drop out."""
    n = costs.shape[0]
    k = max(1, math.ceil(n / 2))
    if k == n:
        return costs.mean(0)
    if n == 4:  # the two smallest of four by a min/max network (much faster than topk on the CPU)
        lo1, hi1 = torch.minimum(costs[0], costs[1]), torch.maximum(costs[0], costs[1])
        lo2, hi2 = torch.minimum(costs[2], costs[3]), torch.maximum(costs[2], costs[3])
        second = torch.minimum(torch.maximum(lo1, lo2), torch.minimum(hi1, hi2))
        return 0.5 * (torch.minimum(lo1, lo2) + second)
    return torch.topk(costs, k, dim=0, largest=False).values.mean(0)


def cost_factor(width: int, height: int, cost_width: int) -> int:
    """Integer reduction from the working size to the plane-sweep size: about as many pixels as a
    ``cost_width x 3/4 cost_width`` image (for a 4:3 image exactly ``round(width / cost_width)``)."""
    return max(1, round(math.sqrt(width * height * 4 / 3) / cost_width))


def working_images(scene: Scene, max_side: int, images: list | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """Every photo at the working size (RGB uint8, area filter; ``images`` may give them already loaded, at full or
    working size) with its lens distortion undone there (``server.pipeline.lens``: the sweep and the renderer are
    pinhole), and the (V, 3, 3) intrinsics scaled with them."""
    from server.pipeline.lens import undistort

    out, Ks = [], []
    for i, view in enumerate(scene.views):
        W, H = view.camera.width, view.camera.height
        w, h = working_size(W, H, max_side)
        img = images[i] if images is not None else scene.load_image(i)
        if (img.shape[1], img.shape[0]) not in ((W, H), (w, h)):
            raise SceneError(f"image {view.name!r} is {img.shape[1]}x{img.shape[0]} but the scene says {W}x{H}")
        K = scale_intrinsics(view.camera.K, w / W, h / H)
        out.append(undistort(_resize(img, w, h), K, view.camera.distortion))
        Ks.append(K)
    return out, np.stack(Ks)


@dataclass(frozen=True)
class _Views:
    """The basis views as the build sees them: working-size images (uint8) and their cameras, the same at the cost
    resolution (float32 [0, 1]), each view's plane depths and disparity step, and its nearest neighbours."""

    work: list  # (H, W, 3) uint8 per view, the working size
    Ks: np.ndarray  # (V, 3, 3) at the working size
    poses: np.ndarray  # (V, 3, 4) cam_from_world
    depths: np.ndarray  # (V, D) plane depths, near to far
    disp_step: np.ndarray  # (V,) disparity between neighbouring planes
    nbrs: np.ndarray  # (V, k) the neighbours each view's sweep compares against
    small: list  # (h, w, 3) float32 per view, the cost resolution
    Ks_small: list  # (3, 3) per view, at the cost resolution


def _views_for_build(scene: Scene, params: MPIParams, images: list | None) -> _Views:
    V, D = len(scene.views), params.planes
    work, Ks = working_images(scene, params.max_side, images)
    poses = np.stack([np.asarray(v.cam_from_world, float)[:3] for v in scene.views])
    bounds = [scene.view_bounds(i) for i in range(V)]
    depths = np.stack([plane_depths(b.near, b.far, D) for b in bounds])
    disp_step = np.array([(1.0 / b.near - 1.0 / b.far) / max(D - 1, 1) for b in bounds])
    depth_scale = float(np.median([2.0 / (1.0 / b.near + 1.0 / b.far) for b in bounds]))
    nbrs = nearest_views(camera_center(poses), viewing_direction(poses), depth_scale, params.neighbors)
    # images at the cost resolution (float32 [0, 1]); the working-size ones are converted one view at a time
    small, Ks_small = [], []
    for i, img in enumerate(work):
        H, W = img.shape[:2]
        f = cost_factor(W, H, params.cost_width)
        w, h = max(8, W // f), max(8, H // f)
        small.append(_resize(img.astype(np.float32) / 255.0, w, h))
        Ks_small.append(scale_intrinsics(Ks[i], w / W, h / H))
    return _Views(work, Ks, poses, depths, disp_step, nbrs, small, Ks_small)


def _build(
    scene: Scene,
    params: MPIParams,
    device: torch.device,
    progress,
    folder: Path | None,
    key: str,
    only=None,
    images: list | None = None,
    keep: int | None = KEEP_CACHES,
) -> MPISet:
    """Pass 1 (the plane sweep, every view) then pass 2 (layers and full-size RGBA, every view or ``only``)."""
    views = _views_for_build(scene, params, images)
    total_steps, done = 2 * len(views.work), 0

    def tick():
        nonlocal done
        done += 1
        if progress:
            progress(done / total_steps)

    spill = tempfile.TemporaryDirectory(prefix="vantage-mpi-")  # pass 1's distributions, until pass 2 takes them
    try:
        dists, modes = _sweep(views, params, device, tick, Path(spill.name))
        return _layers_pass(scene, views, dists, modes, params, device, folder, key, only, keep, tick)
    finally:
        spill.cleanup()


def _sweep(views: _Views, params: MPIParams, device: torch.device, tick, spill: Path):
    """Pass 1: a plane sweep at the cost resolution -> each view's depth distribution (spilled to ``spill``: V of
    them would not fit in memory for a long capture) and the disparity of its most likely plane."""
    dists: list[Path] = []
    modes: list[np.ndarray] = []
    small, Ks_small, poses, depths = views.small, views.Ks_small, views.poses, views.depths
    for r in range(len(small)):
        h, w = small[r].shape[:2]
        ref = torch.from_numpy(small[r]).to(device)
        costs = []
        for j in views.nbrs[r]:
            Hs = plane_homographies(Ks_small[r], poses[r], Ks_small[j], poses[j], depths[r], plane_in="a")
            if use_torch_warps(device):
                src = np.concatenate([small[j], np.ones(small[j].shape[:2] + (1,), np.float32)], axis=-1)
                costs.append(_sweep_cost(ref, _warp_planes(src, Hs, w, h, device), params))
            else:
                costs.append(torch.from_numpy(_sweep_cost_cv2(small[r], small[j], Hs, params)))
        cost = _robust_aggregate(torch.stack(costs))
        if params.guided_eps > 0:
            cost = _guided(small[r], cost, params.guided_radius, params.guided_eps)
        if params.relative_cost:  # scale-free: relative to the pixel's mean cost over the planes
            cost = cost / (cost.mean(0, keepdim=True) + 1e-3)
        p = torch.softmax(-cost / params.temperature, dim=0)
        dists.append(spill / f"p-{r:04d}.npy")
        np.save(dists[-1], p.cpu().numpy())
        disp = (1.0 / torch.as_tensor(depths[r], dtype=torch.float32, device=device))[torch.argmax(p, dim=0)]
        modes.append(disp.cpu().numpy())
        tick()
    return dists, modes


def _layers_pass(
    scene: Scene,
    views: _Views,
    dists: list[Path],
    modes: list[np.ndarray],
    params: MPIParams,
    device: torch.device,
    folder: Path | None,
    key: str,
    only,
    keep: int | None,
    tick,
) -> MPISet:
    """Pass 2: visibility-weighted neighbour colours and hidden layers (cost resolution), full-size RGBA, written
    to a temporary folder beside ``folder`` and moved into the cache when every view is done."""
    rgba_out: list = []  # (None for a view left out by ``only``)
    tmp = None
    if folder is not None:
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        for r in range(len(views.work)):
            if only is not None and r not in only:  # (tuning: build a subset)
                rgba_out.append(None)
                continue
            p = torch.from_numpy(np.load(dists[r])).to(device)
            alpha, vis_ref, nbr_col = _layers(r, views, modes, p, params, device)
            rgba_out.append(_full_rgba(views.work[r].astype(np.float32) / 255.0, alpha, vis_ref, nbr_col, r, tmp))
            tick()
        mpis = MPISet(
            rgba_out, views.depths, views.Ks, views.poses, [v.name for v in scene.views], params.to_json(), key
        )
        if tmp is not None and folder is not None:
            mpis = _finish_cache(tmp, folder, mpis, keep)
            tmp = None
        return mpis
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def _layers(r: int, views: _Views, modes, p: torch.Tensor, params: MPIParams, device: torch.device):
    """At the cost resolution: alphas (D, h, w), visibility from the reference (D, h, w) and the colour the
    neighbours that see each plane point agree on (D, h, w, 3)."""
    small, Ks_small, poses, depths = views.small, views.Ks_small, views.poses, views.depths
    h, w = small[r].shape[:2]
    D = params.planes
    z = torch.as_tensor(depths[r], dtype=torch.float32, device=device)
    # P(surface at or behind the plane) = the plane's transmittance from r; a plane counts as seen from r unless that
    # is clearly small, so the reference's own colour wins wherever its depth is merely uncertain
    vis_ref = (_cumsum_back(p) / params.visible_at).clamp(0.0, 1.0)
    ref = torch.from_numpy(small[r]).to(device)
    num = 1e-3 * ref[None].expand(D, -1, -1, -1)  # falls back to the reference where no neighbour sees
    den = torch.full((D, h, w), 1e-3, device=device)
    Kinv = np.linalg.inv(Ks_small[r])
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ Kinv.T  # (h, w, 3), z = 1
    seen = []
    for j in views.nbrs[r]:
        Hs = plane_homographies(Ks_small[r], poses[r], Ks_small[j], poses[j], depths[r], plane_in="a")
        src = np.concatenate([small[j], modes[j][..., None], np.ones(small[j].shape[:2] + (1,), np.float32)], -1)
        wp = _warp_planes(src, Hs, w, h, device)  # (D, h, w, 5)
        col, surf, valid = wp[..., :3], wp[..., 3], (wp[..., 4] > 0.999).float()
        R_jr = poses[j][:, :3] @ poses[r][:, :3].T
        t_jr = poses[j][:, 3] - R_jr @ poses[r][:, 3]
        a = torch.as_tensor(rays @ R_jr[2], dtype=torch.float32, device=device)  # (h, w)
        disp_j = 1.0 / (z[:, None, None] * a[None] + float(t_jr[2])).clamp_min(1e-6)  # plane points seen from j
        step = float(views.disp_step[j])
        vis = torch.sigmoid((disp_j - surf + 1.5 * step) / (0.5 * step)) * valid
        num = num + vis[..., None] * col
        den = den + vis
        seen.append((col, vis))
    nbr_col = num / den[..., None]
    alpha = alphas_from_distribution(p)
    if params.hidden_layers and len(seen) >= 2:
        alpha = _hidden_alphas(alpha, vis_ref, seen, nbr_col, params)
    return alpha, vis_ref, nbr_col


def _full_rgba(
    ref_full: np.ndarray, alpha: torch.Tensor, vis_ref: torch.Tensor, nbr_col: torch.Tensor, r: int, tmp: Path | None
) -> np.ndarray:
    """(D, H, W, 4) uint8: the reference's own colour where it sees a plane, the neighbours' where it does not;
    alphas and visibility upsampled from the cost resolution."""
    H, W = ref_full.shape[:2]
    D = alpha.shape[0]
    out = np.empty((D, H, W, 4), np.uint8)
    a_np = alpha.cpu().numpy()
    v_np = vis_ref.cpu().numpy()
    c_np = nbr_col.cpu().numpy()
    ref255 = np.ascontiguousarray(ref_full * 255.0, dtype=np.float32)
    for d in range(D):
        a = cv2.resize(a_np[d], (W, H), interpolation=cv2.INTER_LINEAR)
        vis = cv2.resize(v_np[d], (W, H), interpolation=cv2.INTER_LINEAR)
        col = cv2.resize(c_np[d], (W, H), interpolation=cv2.INTER_LINEAR) * 255.0
        rgb = cv2.blendLinear(ref255, col, vis, 1.0 - vis)
        out[d] = cv2.merge([cv2.convertScaleAbs(rgb), cv2.convertScaleAbs(a, alpha=255.0)])
    if tmp is not None:
        path = tmp / f"view-{r:04d}.npy"
        np.save(path, out)
        return np.load(path, mmap_mode="r")
    return out


def _hidden_alphas(
    alpha: torch.Tensor, vis_ref: torch.Tensor, warped_cols, color: torch.Tensor, params: MPIParams
) -> torch.Tensor:
    """Alphas for the planes the reference cannot see, from the agreement of the neighbours that do see them."""
    cost_num = torch.zeros_like(alpha)
    wsum = torch.zeros_like(alpha)
    for col, vis in warped_cols:
        diff = (col - color).abs().mean(-1).clamp_max(params.truncation)
        cost_num += vis * diff
        wsum += vis
    seen = (wsum > 1.5).float()  # at least two neighbours see the point
    cost = torch.where(seen > 0, cost_num / wsum.clamp_min(1e-6), torch.full_like(cost_num, params.truncation))
    cost = _box(cost, params.window)
    p_hidden = torch.softmax(-cost / params.temperature, dim=0)
    a_hidden = alphas_from_distribution(p_hidden)
    # the reference's alphas where it sees the plane, the neighbours' where it does not
    return vis_ref * alpha + (1.0 - vis_ref) * a_hidden
