"""Render any pose from the MPIs: warp every plane of the nearest MPIs (plane homography, the thesis's Eq. 4.2),
composite back to front ("over"), and blend the MPIs' renderings as LLFF does, favouring near MPIs and the pixels
they actually cover.

``coverage`` is, per pixel, the largest accumulated alpha among the blended MPIs: 1 inside some MPI's frustum (every
MPI's back plane is opaque), 0 where no MPI sees. Many poses render in one call; rendering smaller than the MPIs uses
a downsampled (premultiplied, area-filtered) MPI level, so 256 px candidates cost about a quarter of full size.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from server.errors import VantageError
from server.pipeline.geometry import camera_center, viewing_direction
from server.pipeline.homography import plane_homographies, resolve_device, use_torch_warps, warp_cv2, warp_torch
from server.pipeline.budget import ByteLRU
from server.pipeline.detail import MIN_UPSAMPLING, PhotoDetail
from server.pipeline.mpi import MPIPlanes, MPISet, level_factor, pose_distances


DEFAULT_NUM_MPIS = 4  # 3: -0.3 dB on held-out views, 20 % faster (measured)
DEVICE_CACHE_BYTES = 2 * 2**30  # MPIs kept on the accelerator for an in-memory (not streamed) set


@dataclass
class Rendering:
    """``rgb`` (N, H, W, 3) uint8 and ``coverage`` (N, H, W) float32 in [0, 1]; ``mpi_indices`` (N, M) the MPIs used."""

    rgb: np.ndarray
    coverage: np.ndarray
    mpi_indices: np.ndarray


def _as_batch(K, cam_from_world) -> tuple[np.ndarray, np.ndarray]:
    poses = np.asarray(cam_from_world, dtype=np.float64)
    if poses.ndim == 2:
        poses = poses[None]
    if poses.ndim != 3 or poses.shape[1:] not in ((3, 4), (4, 4)):
        raise VantageError(f"cam_from_world must be (N, 3, 4), got shape {list(poses.shape)}")
    poses = poses[:, :3]
    Ks = np.asarray(K, dtype=np.float64)
    if Ks.shape == (3, 3):
        Ks = np.broadcast_to(Ks, (len(poses), 3, 3))
    if Ks.shape != (len(poses), 3, 3):
        raise VantageError(f"K must be (3, 3) or (N, 3, 3) with N = {len(poses)}, got shape {list(Ks.shape)}")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(Ks))):
        raise VantageError("K and cam_from_world must be finite numbers")
    return Ks, poses


BLEND_POWER = 2.0  # blending weight of an MPI: 1 / pose distance ** BLEND_POWER (1 and 4 measured worse)


def blend_weights(mpis: MPISet, poses: np.ndarray, num_mpis: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, M) indices of the nearest MPIs per pose and their blending weights (inverse distance, normalised)."""
    depth_scale = float(np.median(mpis.depths[:, [0, -1]].mean(1)))
    centers = mpis.centers
    dist = pose_distances(camera_center(poses), viewing_direction(poses), centers, mpis.directions, depth_scale)
    M = max(1, min(num_mpis, len(mpis)))
    idx = np.argsort(dist, axis=1, kind="stable")[:, :M]
    d = np.take_along_axis(dist, idx, axis=1)
    if len(mpis) > 1:
        spacing = np.median(
            np.sort(pose_distances(centers, mpis.directions, centers, mpis.directions, depth_scale), axis=1)[:, 1]
        )
    else:
        spacing = depth_scale * 0.1
    w = 1.0 / (d + 1e-3 * max(spacing, 1e-9)) ** BLEND_POWER
    return idx, w / w.sum(1, keepdims=True)


FEATHER_PX = 0.04  # blending weights ramp up over this fraction of an MPI's width from its border
FEATHER_FLOOR = 1e-3  # so a pixel seen only near some MPI's border still gets that MPI's colour
_FEATHERS: dict = {}


def feather(width: int, height: int) -> np.ndarray:
    """(H, W) float32 blending window of an MPI: 1 inside, ramping to 0 at its border, so the seams where one
    MPI's frustum ends (and its opaque back plane shows through half-covered pixels) blend smoothly into the next."""
    key = (width, height)
    if key not in _FEATHERS:
        ramp = max(1.0, FEATHER_PX * width)
        x = np.minimum(np.arange(width) + 0.5, width - np.arange(width) - 0.5)
        y = np.minimum(np.arange(height) + 0.5, height - np.arange(height) - 0.5)
        _FEATHERS[key] = np.clip(np.minimum(x[None, :], y[:, None]) / ramp, 0.0, 1.0).astype(np.float32)
    return _FEATHERS[key]


# Off by default for view synthesis: +0.22 dB on flower images_8 and +0.67 dB on the synthetic scene (sigma 20), but
# -0.05 dB on fox (the test scene: it loses on the views far from every photo) and 20-40 % more render time
# (docs/view-synthesis.md#robust-blend). ``render_views(robust_sigma=20)`` turns it on; the recommender's finalists
# use it per pixel without widening (``decision.DecisionConfig.robust_*``), which decides better.
ROBUST_SIGMA = 0.0  # grey levels (10-40 measured on flower images_8 and the synthetic scene)
ROBUST_SPREAD = 1.0  # sigma^2 grows by this x the MPIs' median disagreement: where all disagree, the plain mean
ROBUST_WINDOW = 3  # px: an MPI's disagreement is judged over this window (shift-stabler weights, +0.01 dB)


@dataclass(frozen=True)
class RobustBlend:
    """How ``robust_blend`` weighs the MPIs of a rendering: off for ``sigma <= 0`` (the plain weighted mean).
    The view-synthesis defaults (window 3, widened by the MPIs' median disagreement) favour PSNR; the recommender's
    finalists use a per-pixel blend without widening (``decision.DecisionConfig``), which removes a ghost wherever
    most MPIs agree."""

    sigma: float = ROBUST_SIGMA  # grey levels
    window: int = ROBUST_WINDOW  # px
    spread: float = ROBUST_SPREAD  # x the MPIs' median squared disagreement, added to sigma^2


def as_robust(robust: RobustBlend | float) -> RobustBlend:
    """A ``RobustBlend`` from one, or from a sigma alone (the other settings at their defaults)."""
    return robust if isinstance(robust, RobustBlend) else RobustBlend(float(robust))


def _box_mean(x: torch.Tensor, size: int) -> torch.Tensor:
    """(..., H, W) averaged over a ``size`` x ``size`` window (edges: over the pixels inside)."""
    if size <= 1:
        return x
    flat = x.reshape(-1, 1, *x.shape[-2:])
    return torch.nn.functional.avg_pool2d(flat, size, 1, size // 2, count_include_pad=False).reshape(x.shape)


def robust_blend(
    colors: list[torch.Tensor],
    weights: list[torch.Tensor],
    sigma: float,
    iterations: int = 2,
    channel_dim: int = -1,
    window: int = ROBUST_WINDOW,
    spread: float = ROBUST_SPREAD,
) -> torch.Tensor:
    """Blend the MPIs' straight colours (one tensor each, colour along ``channel_dim``) with their per-pixel weights
    (the same shape without that dim, the last two H, W), down-weighting per pixel an MPI whose colour is far from
    the blend: Cauchy weights ``1 / (1 + r^2 / s^2)``, ``r`` the RMS difference in grey levels over a ``window``,
    ``s^2 = sigma^2 + spread x`` the median ``r^2`` of the MPIs, re-estimated ``iterations`` times. Where one
    MPI's geometry is off at an edge, the blend keeps the agreeing ones instead of a ghost; where they agree, or all
    disagree (no majority to trust: the mean is the least-squares guess), it is the plain weighted mean, as it is for
    ``sigma <= 0``."""

    def mean_of(ws: list[torch.Tensor]) -> torch.Tensor:
        num = torch.stack([w.unsqueeze(channel_dim) * c for w, c in zip(ws, colors)]).sum(0)
        return num / torch.stack(ws).sum(0).clamp_min(1e-6).unsqueeze(channel_dim)

    mean = mean_of(weights)
    scale = 1.0 / (colors[0].shape[channel_dim] * sigma**2) if sigma > 0 else 0.0
    for _ in range(iterations if sigma > 0 else 0):
        r2 = [_box_mean(((c - mean) ** 2).sum(channel_dim), window) for c in colors]
        widen = 1.0 + torch.stack(r2).median(0).values * (spread * scale)
        mean = mean_of([w / (1.0 + r * scale / widen) for w, r in zip(weights, r2)])
    return mean


def render_views(
    mpis: MPISet,
    K,
    cam_from_world,
    width: int,
    height: int,
    device=None,
    batch_size: int | None = None,
    num_mpis: int = DEFAULT_NUM_MPIS,
    photo_detail: PhotoDetail | None = None,
    robust_sigma: RobustBlend | float = ROBUST_SIGMA,
) -> Rendering:
    """Render N poses: ``K`` (3, 3) or (N, 3, 3) for ``width x height`` (the caller scales it), ``cam_from_world``
    (N, 3, 4). ``batch_size`` bounds how many poses are warped together on an accelerator. ``photo_detail``
    (`server.pipeline.detail`, for views larger than the MPIs: full-size view synthesis) upsamples the planes of
    such a view before the warp and adds the photos' residual detail, on either path. The recommender's own
    renderings do without (its finalists' 2x jitter renders keep the direct warp its benchmarks were measured with).
    ``robust_sigma`` > 0 blends the MPIs with `robust_blend` (grey levels; off by default, see ``ROBUST_SIGMA``);
    a ``RobustBlend`` gives its window and widening too."""
    if width < 1 or height < 1:
        raise VantageError(f"width and height must be positive, got {width}x{height}")
    Ks, poses = _as_batch(K, cam_from_world)
    N = len(poses)
    device = resolve_device(device)
    idx, weights = blend_weights(mpis, poses, num_mpis)
    robust = as_robust(robust_sigma)
    rgb = np.zeros((N, height, width, 3), np.uint8)
    coverage = np.zeros((N, height, width), np.float32)
    if N == 0:
        return Rendering(rgb, coverage, idx)
    if use_torch_warps(device):
        _render_torch(
            mpis,
            Ks,
            poses,
            width,
            height,
            idx,
            weights,
            device,
            batch_size or 16,
            rgb,
            coverage,
            robust,
            photo_detail,
        )
    else:
        for n in mpi_order(idx):  # poses that share MPIs one after the other: a streamed set loads each MPI ~once
            rgb[n], coverage[n] = _render_one_cpu(
                mpis, Ks[n], poses[n], width, height, idx[n], weights[n], photo_detail, robust
            )
    return Rendering(rgb, coverage, idx)


def mpi_order(idx: np.ndarray) -> np.ndarray:
    """An order of the poses (rows of ``idx``, their nearest MPIs) in which consecutive poses share MPIs."""
    if len(idx) == 0:
        return np.zeros(0, int)
    return np.lexsort(np.sort(idx, axis=1).T[::-1])


def composite_over(colors: np.ndarray, alphas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-to-front "over" of planes (D, ..., 3) with alphas (D, ...) in [0, 1], plane 0 farthest:
    premultiplied colour (..., 3) and accumulated alpha (...)."""
    acc = np.zeros(colors.shape[1:], np.float64)
    acc_a = np.zeros(alphas.shape[1:], np.float64)
    for c, a in zip(colors, alphas):
        acc = acc * (1.0 - a[..., None]) + c * a[..., None]
        acc_a = acc_a * (1.0 - a) + a
    return acc, acc_a


def _render_one_cpu(
    mpis: MPISet,
    K,
    pose,
    width,
    height,
    idx,
    weights,
    photo_detail: PhotoDetail | None = None,
    robust: RobustBlend = RobustBlend(),
):
    """CPU path: OpenCV warps and ``blendLinear`` "over" (acc = (1 - a) acc + a c, with the plane's alpha channel
    set to 1 so the same blend accumulates alpha): about 4 ms a plane at 504x378 on 2 busy cores.

    With ``photo_detail``, a rendering larger than the MPI it samples (``MIN_UPSAMPLING``) upsamples each plane to
    its photo's size in the MPI's own frame first (``_upsampled_source``): a warp straight from the small plane
    fades its outermost half pixel to transparent, which at 3x is a 1.5 px seam wherever an MPI's border falls in
    the view (fox frame 0001: 27.9 dB against 30.5); and adds the photo's residual (about 3x the time in all)."""
    num = np.zeros((height, width, 3), np.float32)
    den = np.zeros((height, width), np.float32)
    cover = np.zeros((height, width), np.float32)
    seen = np.zeros((height, width), np.float32)  # blending-weighted coverage, without the feather
    colors, omegas = [], []
    for s, w in zip(idx, weights):
        W_s, _ = mpis.size(s)
        rgba, K_s = mpis.level(s, level_factor(W_s, width))
        Hs = plane_homographies(K, pose, K_s, mpis.cam_from_world[s], mpis.depths[s], plane_in="b")
        up = _upsampled_source(int(s), rgba, width, photo_detail)
        if up is not None:
            size, K_up, extra = up
            Hs_up = plane_homographies(K, pose, K_up, mpis.cam_from_world[s], mpis.depths[s], plane_in="b")
        acc = np.zeros((height, width, 4), np.float32)  # straight rgb (0..255) over black, alpha (0..255)
        for d in range(len(Hs)):
            if up is None:
                plane = warp_cv2(rgba[d], Hs[d], width, height)
            elif rgba[d, ..., 3].any():
                big = cv2.resize(rgba[d], size, interpolation=cv2.INTER_LINEAR).astype(np.float32)
                if extra is not None:
                    big[..., :3] += extra
                plane = warp_cv2(big, Hs_up[d], width, height)
            else:
                continue
            a = plane[..., 3].astype(np.float32) * (1.0 / 255.0)
            if not a.any():
                continue
            plane[..., 3] = 255
            acc = cv2.blendLinear(acc, plane.astype(np.float32), 1.0 - a, a)
        alpha = acc[..., 3] * (1.0 / 255.0)
        mid = len(Hs) // 2
        f = warp_cv2(feather(rgba.shape[2], rgba.shape[1]), Hs[mid], width, height) + FEATHER_FLOOR
        num += (w * f)[..., None] * acc[..., :3]
        den += w * f * alpha
        seen += w * alpha
        np.maximum(cover, alpha, out=cover)
        if robust.sigma > 0:
            colors.append(torch.from_numpy(acc[..., :3] / np.maximum(alpha, 1e-6)[..., None]))
            omegas.append(torch.from_numpy(w * f * alpha))
    if robust.sigma > 0 and len(colors) > 1:
        out = robust_blend(colors, omegas, robust.sigma, window=robust.window, spread=robust.spread).numpy()
    else:
        out = num / np.maximum(den, 1e-6)[..., None]
    # holes: where the near MPIs see little (feathered: frustum seams count as half seen); a basis pose keeps its view
    out = fill_holes(out, np.clip(np.maximum(den, seen), 0.0, 1.0))
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), np.clip(cover, 0.0, 1.0)


def _upsampled_source(s: int, rgba: np.ndarray, width: int, photo_detail: PhotoDetail | None):
    """With ``photo_detail`` and a rendering ``width`` pixels wide at least ``MIN_UPSAMPLING`` times the MPI's (D, H,
    W, 4) planes: the size (w, h) to upsample them to, its K, and the residual to add to their colour (or None);
    else None (the planes are warped as they are)."""
    if photo_detail is None or width < MIN_UPSAMPLING * rgba.shape[2]:
        return None
    return photo_detail.source(s, rgba)


def fill_holes(rgb: np.ndarray, weight: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Push-pull fill: pixels with ``weight`` below ``threshold`` (no MPI sees them) take the colour of the covered
    pixels around them, smoothly extrapolated from a weighted image pyramid, so a rendering has no black bands;
    ``coverage`` still reports them as uncovered. An image with no coverage at all stays black."""
    w = np.where(weight >= threshold, 1.0, weight / threshold).astype(np.float32)
    if w.min() >= 1.0 or w.max() <= 0.0:
        return rgb if w.max() > 0 else np.zeros_like(rgb)
    levels: list[tuple[np.ndarray, np.ndarray]] = [(rgb.astype(np.float32) * w[..., None], w)]
    while max(levels[-1][1].shape) > 1 and levels[-1][1].min() < 1e-3:  # until every cell has seen colour
        c, ww = levels[-1]
        size = (max(1, c.shape[1] // 2), max(1, c.shape[0] // 2))
        levels.append(
            (cv2.resize(c, size, interpolation=cv2.INTER_AREA), cv2.resize(ww, size, interpolation=cv2.INTER_AREA))
        )
    filled = levels[-1][0] / np.maximum(levels[-1][1], 1e-6)[..., None]
    for c, ww in reversed(levels[:-1]):
        up = cv2.resize(filled, (c.shape[1], c.shape[0]), interpolation=cv2.INTER_LINEAR)
        a = np.clip(ww, 0.0, 1.0)[..., None]
        own = c / np.maximum(ww, 1e-6)[..., None]
        filled = a * own + (1.0 - a) * up
    return np.where(w[..., None] >= 1.0, rgb, filled)


def _render_torch(
    mpis: MPISet,
    Ks,
    poses,
    width,
    height,
    idx,
    weights,
    device,
    batch_size,
    rgb,
    coverage,
    robust: RobustBlend = RobustBlend(),
    photo_detail: PhotoDetail | None = None,
):
    """Accelerator path: per MPI, all poses that use it warped together with ``grid_sample``. With
    ``photo_detail``, a rendering larger than the MPI upsamples each plane (and adds the photo's residual) in the
    MPI's own frame before the warp, as the CPU path does (``_upsampled_source``)."""
    N = len(poses)
    # the device copies of the MPIs (and levels) in use, bounded like the set's own memory; batches of poses that
    # share MPIs, so each is copied to the device about once
    memory = mpis.rgba.memory.max_bytes if isinstance(mpis.rgba, MPIPlanes) else DEVICE_CACHE_BYTES
    cache = ByteLRU(memory)
    order = mpi_order(idx)
    for start in range(0, N, batch_size):
        sel = order[start : start + batch_size]
        num = torch.zeros((len(sel), 3, height, width), device=device)
        seen = torch.zeros((len(sel), height, width), device=device)
        den = torch.zeros((len(sel), height, width), device=device)
        cover = torch.zeros((len(sel), height, width), device=device)
        M = idx.shape[1]
        if robust.sigma > 0 and M > 1:  # per slot (k-th nearest MPI): its straight colour and blending weight
            slot_rgb = torch.zeros((M, len(sel), 3, height, width), device=device)
            slot_w = torch.zeros((M, len(sel), height, width), device=device)
        for s in np.unique(idx[sel]):
            rows, slots = np.nonzero(idx[sel] == s)
            W_s, _ = mpis.size(s)
            factor = level_factor(W_s, width)
            entry = cache.get((s, factor))
            if entry is None:
                rgba, K_s = mpis.level(s, factor)
                entry = (torch.as_tensor(np.asarray(rgba), device=device).permute(0, 3, 1, 2), K_s)
                cache[(s, factor)] = entry
            planes, K_s = entry
            K_rows, pose_rows = Ks[sel[rows]], poses[sel[rows]]
            Hs = _pose_homographies(K_rows, pose_rows, K_s, mpis.cam_from_world[s], mpis.depths[s], device)
            up = None
            if photo_detail is not None and width >= MIN_UPSAMPLING * W_s:  # (the residual is made from the planes)
                up = _upsampled_source(int(s), np.asarray(mpis.level(s, factor)[0]), width, photo_detail)
            H_warp, extra = Hs, None
            if up is not None:
                size, K_up, residual = up
                H_warp = _pose_homographies(K_rows, pose_rows, K_up, mpis.cam_from_world[s], mpis.depths[s], device)
                if residual is not None:
                    extra = torch.as_tensor(residual, device=device).permute(2, 0, 1).div(255.0)
            acc = torch.zeros((len(rows), 4, height, width), device=device)
            for d in range(planes.shape[0]):
                src = planes[d].float().div_(255.0)[None]
                if up is not None:
                    if not bool(planes[d, 3].any()):
                        continue
                    src = torch.nn.functional.interpolate(src, size=(size[1], size[0]), mode="bilinear")
                    if extra is not None:
                        src = torch.cat([src[:, :3] + extra[None], src[:, 3:]], dim=1)
                p = warp_torch(src.expand(len(rows), -1, -1, -1), H_warp[:, d], width, height)
                a = p[:, 3:4]
                acc = acc * (1.0 - a) + torch.cat([p[:, :3] * a, a], dim=1)
            w = torch.as_tensor(weights[sel[rows], slots], dtype=torch.float32, device=device)
            fe = torch.as_tensor(feather(planes.shape[3], planes.shape[2]), device=device)[None, None]
            f = warp_torch(fe.expand(len(rows), -1, -1, -1), Hs[:, planes.shape[0] // 2], width, height)[:, 0]
            wb = w
            w = w[:, None, None] * (f + FEATHER_FLOOR)
            rt = torch.as_tensor(rows, device=device)
            num.index_add_(0, rt, w[:, None] * acc[:, :3])
            den.index_add_(0, rt, w * acc[:, 3])
            seen.index_add_(0, rt, wb[:, None, None] * acc[:, 3])
            cover[rt] = torch.maximum(cover[rt], acc[:, 3])
            if robust.sigma > 0 and M > 1:
                st = torch.as_tensor(slots, device=device)
                slot_rgb[st, rt] = acc[:, :3] / acc[:, 3:4].clamp_min(1e-6)
                slot_w[st, rt] = w * acc[:, 3]
        if robust.sigma > 0 and M > 1:
            blend = robust_blend(  # (colours 0..1)
                list(slot_rgb),
                list(slot_w),
                robust.sigma / 255.0,
                channel_dim=1,
                window=robust.window,
                spread=robust.spread,
            )
        else:
            blend = num / den.clamp_min(1e-6)[:, None]
        out = (blend * 255.0).permute(0, 2, 3, 1).cpu().numpy()
        den_np = torch.maximum(den, seen).clamp(0, 1).cpu().numpy()
        for k, n in enumerate(sel):
            filled = fill_holes(out[k], den_np[k])
            rgb[n] = np.clip(filled + 0.5, 0, 255).astype(np.uint8)
        coverage[sel] = cover.clamp(0, 1).cpu().numpy()


def _pose_homographies(Ks, poses, K_src, src_from_world, depths, device) -> torch.Tensor:
    """(n, D, 3, 3) plane homographies from each pose's pixels (``Ks``, ``poses``) to an MPI's planes seen by
    ``K_src``, on ``device``."""
    H = [plane_homographies(K, pose, K_src, src_from_world, depths, plane_in="b") for K, pose in zip(Ks, poses)]
    return torch.as_tensor(np.stack(H), dtype=torch.float32, device=device)


def mpi_disagreement(
    mpis: MPISet, K, cam_from_world, width: int, height: int, num_mpis: int = DEFAULT_NUM_MPIS, blur_px: float = 1.0
) -> np.ndarray:
    """(N,) how much the MPIs a rendering blends disagree: each pose is rendered from each of its ``num_mpis``
    nearest MPIs alone, and the mean absolute deviation of those renderings from their mean (grey levels 0-255,
    lightly blurred, over the pixels all of them cover) is returned; NaN where they share no pixel.

    Where the MPIs agree the blend is a faithful view; where they disagree it is ghosted or smeared, whatever a
    scorer says of it. Rendered on the CPU at the given (small) size: it is meant for a few finalists."""
    Ks, poses = _as_batch(K, cam_from_world)
    idx, _ = blend_weights(mpis, poses, num_mpis)
    out = np.full(len(poses), np.nan)
    for n in range(len(poses)):
        renders, covered = [], []
        for j in idx[n]:
            rgb, cov = _render_one_cpu(mpis, Ks[n], poses[n], width, height, np.array([j]), np.array([1.0]))
            renders.append(
                cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), blur_px) if blur_px > 0 else rgb.astype(np.float32)
            )
            covered.append(cov > 0.5)
        stack = np.stack(renders)
        both = np.stack(covered).all(0)
        if both.any() and len(stack) > 1:
            out[n] = float(np.abs(stack - stack.mean(0, keepdims=True)).mean(-1)[:, both].mean())
        elif both.any():
            out[n] = 0.0
    return out
