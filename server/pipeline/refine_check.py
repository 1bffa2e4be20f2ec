"""Is a pose refinement better? Judged by something bundle adjustment did not optimise: the photometric error of
leave-out renderings.

Bundle adjustment minimises reprojection error, so its own residual cannot say whether the poses got better: on flower
a pinhole adjustment of exact poses lands 0.15 deg off at the same mean reprojection error (0.805 vs 0.804 px with the
lens modelled), and costs 6 dB of held-out PSNR. The photos can tell. A few probe views spread over the capture are
held out, small MPIs are built from the other views with the given poses and with the refined ones, and each probe is
rendered two ways:

* at its own pose of the same set (**consistency**): do the refined poses explain the probe's photo better? This is
  what noisy poses fail and a good refinement fixes (flower, 0.5 deg noise: +6.2 dB);
* at its *given* pose, from both sets of MPIs (**anchor**): do the refined poses still agree with the poses we were
  given? A refinement can be consistent and wrong: the pinhole adjustment above, which absorbs the lens into the
  poses, is more consistent (+0.13 dB) and 2.2 dB worse at the given poses. When the given poses are noisy, the
  anchor is noisy too and its threshold wide.

The refinement is kept when the consistency gain beats its noise (twice the paired standard error of the per-probe
gains, and at least ``MIN_GAIN_DB``) and the anchor loses no more than its own noise allows.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from server.pipeline.geometry import camera_center
from server.pipeline.scene import Scene

MIN_VIEWS = 6  # fewer views cannot spare probes and still build MPIs around them
MIN_GAIN_DB = 0.05  # a gain below this is no gain, whatever its noise
NOISE_FACTOR = 2.0  # the gain must exceed this many paired standard errors
CHECK_MAX_SIDE = 256  # px, long side of the check's MPIs and renderings
CHECK_PLANES = 16
CHECK_COST_WIDTH = 128  # plane-sweep width of the check's MPIs
MIN_COVERAGE = 0.5  # pixels compared: covered by the MPIs under both pose sets


@dataclass
class RefinementCheck:
    """The verdict on one refinement: ``kept`` and why; the leave-out PSNR of the probes (dB, mean) with the given and
    the refined poses, the consistency gain, its noise (paired standard error) and the threshold it had to beat; the
    anchor's gain (both sets rendered at the given probe poses) and the loss it was allowed."""

    kept: bool
    reason: str
    psnr_before_db: float = float("nan")
    psnr_after_db: float = float("nan")
    gain_db: float = float("nan")
    noise_db: float = float("nan")
    threshold_db: float = float("nan")
    anchor_gain_db: float = float("nan")
    anchor_noise_db: float = float("nan")
    anchor_allowed_loss_db: float = float("nan")
    probes: list[str] = field(default_factory=list)
    probe_gains_db: list[float] = field(default_factory=list)
    probe_anchor_gains_db: list[float] = field(default_factory=list)
    size: tuple[int, int] = (0, 0)
    seconds: float = 0.0

    def to_json(self) -> dict:
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, float):
                out[k] = None if not math.isfinite(v) else round(v, 4)
        out["probe_gains_db"] = [round(g, 4) for g in self.probe_gains_db]
        out["probe_anchor_gains_db"] = [round(g, 4) for g in self.probe_anchor_gains_db]
        out["size"] = list(self.size)
        out["measure"] = (
            "leave-out PSNR of probe views rendered from MPIs of the other views: at their own poses "
            "(consistency) and at their given poses (anchor)"
        )
        return out


def probe_indices(centres: np.ndarray, count: int) -> list[int]:
    """``count`` views spread over the capture (farthest-point sampling from the most central view), taken from the
    inner three quarters by distance to the centroid, so every probe has basis views around it to be rendered from."""
    c = np.asarray(centres, dtype=np.float64)
    r = np.linalg.norm(c - c.mean(0), axis=1)
    inner = np.nonzero(r <= np.quantile(r, 0.75) + 1e-12)[0]
    count = max(1, min(int(count), len(inner)))
    chosen = [int(inner[np.argmin(r[inner])])]
    d = np.linalg.norm(c[inner] - c[chosen[0]], axis=1)
    while len(chosen) < count:
        k = int(inner[np.argmax(d)])
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(c[inner] - c[k], axis=1))
    return sorted(chosen)


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, 8-bit range) of two RGB images over the pixels of ``mask``."""
    if not mask.any():
        return float("nan")
    diff = a.astype(np.float64)[mask] - b.astype(np.float64)[mask]
    mse = float(np.mean(diff**2))
    return float("inf") if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def _leave_out_mpis(scene: Scene, probes: list[int], images: list[np.ndarray], device=None):
    """Small MPIs of the views that are not probes."""
    from server.pipeline.mpi import MPIParams, build_mpis

    rest = [i for i in range(len(scene.views)) if i not in probes]
    sub = Scene(
        [scene.views[i] for i in rest], scene.units, scene.source, scene.bounds, scene.root, [], scene.points_world, {}
    )
    params = MPIParams(planes=CHECK_PLANES, max_side=CHECK_MAX_SIDE, cost_width=CHECK_COST_WIDTH)
    return build_mpis(
        sub, planes=CHECK_PLANES, device=device, use_cache=False, params=params, images=[images[i] for i in rest]
    )


def _probe_psnr(mpis, scene: Scene, probes: list[int], images: list[np.ndarray], Ks: np.ndarray, device=None):
    """PSNR (dB) of each probe's rendering at its pose in ``scene`` against its photo, over the covered pixels."""
    from server.pipeline.render import render_views

    h, w = images[probes[0]].shape[:2]
    poses = np.stack([np.asarray(scene.views[i].cam_from_world, np.float64)[:3] for i in probes])
    out = render_views(mpis, Ks[probes], poses, w, h, device=device)
    return np.array([masked_psnr(out.rgb[j], images[i], out.coverage[j] > MIN_COVERAGE) for j, i in enumerate(probes)])


def _paired(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Per-probe gains b - a (finite ones), their mean and its standard error."""
    g = (b - a)[np.isfinite(b - a)]
    if len(g) < 2:
        return g, float("nan"), float("nan")
    return g, float(g.mean()), float(g.std(ddof=1) / math.sqrt(len(g)))


def check_refinement(before: Scene, after: Scene, device=None, probes: int | None = None) -> RefinementCheck:
    """Compare two pose sets of the same views (same images, intrinsics and depth bounds) by leave-out renderings;
    ``after`` is kept only when it renders the probes better from its own poses by more than the noise and no worse
    from the given (``before``) probe poses than the noise allows."""
    from server.pipeline.mpi import working_images

    t0 = time.perf_counter()
    n = len(before.views)
    if n != len(after.views):
        raise ValueError(f"the two scenes have {n} and {len(after.views)} views")
    if n < MIN_VIEWS:
        return RefinementCheck(
            False,
            f"not checked: {n} views are too few to hold some out (need {MIN_VIEWS}); the original poses are kept",
        )
    given = np.stack([np.asarray(v.cam_from_world, np.float64)[:3] for v in before.views])
    if np.array_equal(given, np.stack([np.asarray(v.cam_from_world, np.float64)[:3] for v in after.views])):
        return RefinementCheck(
            False,
            "rejected: the refinement did not move the poses; the original poses are kept",
            gain_db=0.0,
            seconds=time.perf_counter() - t0,
        )
    count = probes or int(np.clip(n // 5, 3, 6))
    idx = probe_indices(camera_center(given), count)
    names = [before.views[i].name for i in idx]
    images, Ks = working_images(before, CHECK_MAX_SIDE)
    h, w = images[idx[0]].shape[:2]
    mpis0 = _leave_out_mpis(before, idx, images, device)
    p0 = _probe_psnr(mpis0, before, idx, images, Ks, device)
    del mpis0
    mpis1 = _leave_out_mpis(after, idx, images, device)
    p1 = _probe_psnr(mpis1, after, idx, images, Ks, device)
    a1 = _probe_psnr(mpis1, before, idx, images, Ks, device)  # the refined MPIs at the given probe poses
    del mpis1
    g, gain, noise = _paired(p0, p1)
    ga, anchor, anchor_noise = _paired(p0, a1)
    if not (math.isfinite(noise) and math.isfinite(anchor_noise)):
        return RefinementCheck(
            False,
            "not checked: the probe views are not covered by the other views' MPIs; the original poses are kept",
            probes=names,
            size=(w, h),
            seconds=time.perf_counter() - t0,
        )
    threshold = max(MIN_GAIN_DB, NOISE_FACTOR * noise)
    allowed = max(MIN_GAIN_DB, NOISE_FACTOR * anchor_noise)
    ok = np.isfinite(p1 - p0)
    before_db, after_db = float(np.mean(p0[ok])), float(np.mean(p1[ok]))
    change = f"leave-out PSNR {before_db:.2f} -> {after_db:.2f} dB ({gain:+.2f} dB"
    if gain <= threshold:
        kept, reason = (
            False,
            (f"rejected, original poses kept: {change}, not above the {threshold:.2f} dB its noise allows)"),
        )
    elif anchor < -allowed:
        kept, reason = (
            False,
            (
                f"rejected, original poses kept: {change}, but {anchor:+.2f} dB at the given poses, "
                f"more than the {allowed:.2f} dB loss its noise allows: the refined poses moved away "
                f"from the given ones)"
            ),
        )
    else:
        kept, reason = (
            True,
            (f"kept: {change}, above the {threshold:.2f} dB its noise allows; {anchor:+.2f} dB at the given poses)"),
        )
    return RefinementCheck(
        kept,
        reason,
        before_db,
        after_db,
        gain,
        noise,
        threshold,
        anchor,
        anchor_noise,
        allowed,
        names,
        [float(x) for x in p1 - p0],
        [float(x) for x in a1 - p0],
        (w, h),
        time.perf_counter() - t0,
    )
