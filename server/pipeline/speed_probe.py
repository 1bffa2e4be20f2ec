"""How fast this machine is right now, against the machine the cost model was fitted on.

The cost model (``cost.py``) counts work in CPU seconds of one reference machine. A cloud VM that shares its host
does not run at one speed: on this project's 2-core VM the same job took 30-45 % less CPU time at one hour than
the hour before, at the same load average, so a model fitted at one hour is off by half at the next. The load
average cannot see that; timing a little of the job's own work can. ``slowness()`` runs a fixed kernel of the
operations the job spends its time in (a bilinear warp of RGBA planes, over-compositing in float32, a soft argmin
over a cost volume; NumPy on one thread, about 20 ms) a few times and divides its median CPU time by what it took when
the cost model's coefficients held. CPU time, not wall time: a loaded machine slows the wall clock, which the
load-average factor (``cost.busy_factor``) already counts.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np

# The kernel's median CPU seconds on this project's 2-core VM when the cost model's coefficients held (session 8,
# 2026-12-20 00:00, load 1.0: the probe read 0.018-0.019 s, and the bundled demo took 26.8 s / 44.0 CPU s against
# the model's 30.3 s / 45.4 s).
REFERENCE_SECONDS = 0.019
REPEATS = 9  # timed runs, after one warm-up; the median is kept
CLAMP = (0.25, 4.0)  # a factor outside this says the probe misfired (a frozen VM), not the machine's speed
CACHE_SECONDS = 60.0  # the dashboard asks for an estimate on every page view: probe at most once a minute
ENV_OFF = "VANTAGE_SPEED_PROBE"  # "0": no probe, the slowness is 1 (estimates that do not change between runs)

_cached: tuple[float, float] | None = None  # (monotonic time, slowness)
_lock = threading.Lock()


def _kernel(rng: np.random.Generator, work: int = 1) -> float:
    """About 15 ms of what a recommendation spends its CPU on: a bilinear warp by gathers, over-compositing in
    float32, a soft argmin over a cost volume. NumPy only, so it runs on the calling thread alone."""
    h, w = 120, 160
    planes = rng.random((8 * work, h * w, 4), dtype=np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    sx, sy = np.clip(xs * 1.01 + 0.02 * ys + 0.3, 0, w - 2), np.clip(ys * 0.99 - 0.01 * xs + 0.7, 0, h - 2)
    x0, y0 = sx.astype(np.int32), sy.astype(np.int32)
    fx, fy = (sx - x0).reshape(-1, 1), (sy - y0).reshape(-1, 1)
    i00 = (y0 * w + x0).reshape(-1)
    acc = np.zeros((h * w, 3), np.float32)
    for plane in planes:
        top = plane[i00] * (1 - fx) + plane[i00 + 1] * fx
        bottom = plane[i00 + w] * (1 - fx) + plane[i00 + w + 1] * fx
        warped = top * (1 - fy) + bottom * fy
        alpha = warped[:, 3:4]
        acc = acc * (1 - alpha) + warped[:, :3] * alpha
    cost = rng.random((16 * work, 120, 160), dtype=np.float32) / -0.1
    p = np.exp(cost - cost.max(0))
    return float(acc.sum()) + float((p / p.sum(0)).sum())


def kernel_seconds(repeats: int = REPEATS, work: int = 1) -> float:
    """The kernel's median CPU seconds on the calling thread (``time.thread_time``: the other threads of a server
    process, a job running beside it, do not count)."""
    rng = np.random.default_rng(0)
    _kernel(rng, work)  # warm-up: first-call allocations
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.thread_time()
        _kernel(rng, work)
        times.append(time.thread_time() - t0)
    return float(np.median(times))


def slowness(refresh: bool = False) -> float:
    """How many times the reference machine's CPU seconds a job takes here now (1: as fitted; 1.4: 40 % slower).

    Measured at most once a minute (``CACHE_SECONDS``); ``VANTAGE_SPEED_PROBE=0`` turns it off (then 1.0)."""
    global _cached
    if os.environ.get(ENV_OFF, "1").strip() == "0":
        return 1.0
    with _lock:
        now = time.monotonic()
        if _cached is not None and not refresh and now - _cached[0] < CACHE_SECONDS:
            return _cached[1]
        factor = float(np.clip(kernel_seconds() / REFERENCE_SECONDS, *CLAMP))
        _cached = (now, factor)
        return factor
