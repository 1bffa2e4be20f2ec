"""How fast this machine runs a recommendation, against the machine the cost model was fitted on.

The cost model (``cost.py``) counts work in CPU seconds of one reference machine. Another machine is faster or
slower, and a cloud VM that shares its host does not keep one speed: on this project's 2-core VM a fixed 25 ms
kernel flickers between ~18 and ~30 ms from one second to the next, and the same job took 30-45 % less time at one
hour than the hour before, at the same load average. The load average sees neither. So the estimate's seconds are
scaled by ``slowness()``:

- **from this machine's own recent jobs**: each finished recommendation records how its time after the poses
  compared with the model's (``record``); the history says the recency-weighted geometric mean of the ratios
  (half-life ``HALF_LIFE_HOURS``). A job lasts long enough to average the flicker, so this learns a new machine
  after its first job and follows a drift one job behind.
- **from a probe**, when there is no history or it has grown stale (its weight halves every ``STALE_HOURS`` since
  the newest job; the probe takes the rest): a kernel of the job's own kind of work (``kernel_seconds``: a bilinear
  warp of RGBA planes, over-compositing, a soft argmin; NumPy on the calling thread) timed against what it took when
  the model was fitted. It is a snapshot of the flicker (about +-25 %), but it sees a drift that happened since the
  last job (after an hour without jobs the VM ran 40 % slower: the probe read 1.2, the hour-old history 0.9).

The history is a small JSON file in ``$VANTAGE_STATE_DIR`` (default ``$XDG_STATE_HOME/vantage``, i.e.
``~/.local/state/vantage``), outside the size-capped cache, so a ``vantage cache clear`` or a benchmark's fresh
cache does not forget the machine. ``VANTAGE_SPEED_PROBE=0`` turns both off (slowness 1).
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path

import numpy as np

# The kernel's mean CPU seconds on this project's 2-core VM while the cost model's coefficients held (session 8,
# 2026-12-20 00:00-00:10: a sampler every 3 s read 18-30 ms, mean 24 ms; the demo took 26.8 s against 30.3 s).
REFERENCE_SECONDS = 0.024
REPEATS = 9  # timed runs of the probe, after one warm-up; the median is kept
CLAMP = (0.25, 4.0)  # outside this a reading is a misfire (a frozen VM, a clock jump), not the machine's speed
CACHE_SECONDS = 60.0  # the dashboard asks for an estimate on every page view: look at most once a minute
HALF_LIFE_HOURS = 0.25  # a job 15 minutes old counts half as much as one just finished (with an hour's half-life,
#                         a dozen jobs of an hour ago outweighed the one just done, 40 % slower, after a drift)
STALE_HOURS = 0.5  # the history's weight against the probe halves every this long since its newest job
HISTORY_HOURS = 24.0  # older jobs are forgotten
HISTORY_JOBS = 20  # the file keeps this many
MIN_MODEL_SECONDS = 10.0  # shorter jobs are mostly fixed costs and say little about the speed
ENV_OFF = "VANTAGE_SPEED_PROBE"
FILE_NAME = "machine_speed.json"

_cached: tuple[float, float] | None = None  # (monotonic time, slowness)
_lock = threading.Lock()


def state_dir() -> Path:
    """Where Vantage keeps what it learns about this machine (not a cache: it is never evicted)."""
    env = os.environ.get("VANTAGE_STATE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "vantage"


class _Kernel:
    """About 25 ms (``work`` 4) of what a recommendation spends its CPU on: a bilinear warp by gathers,
    over-compositing in float32, a soft argmin over a cost volume. NumPy on the calling thread, into buffers
    allocated once: a fresh allocation's page faults would time the allocator's state (a new process against one
    that has run a job), not the CPU."""

    def __init__(self, work: int = 4, h: int = 120, w: int = 160):
        rng = np.random.default_rng(0)
        self.planes = rng.random((8 * work, h * w, 4), dtype=np.float32)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        sx = np.clip(xs * 1.01 + 0.02 * ys + 0.3, 0, w - 2)
        sy = np.clip(ys * 0.99 - 0.01 * xs + 0.7, 0, h - 2)
        x0, y0 = sx.astype(np.int32), sy.astype(np.int32)
        self.fx, self.fy = (sx - x0).reshape(-1, 1), (sy - y0).reshape(-1, 1)
        i00 = (y0 * w + x0).reshape(-1)
        self.corners = (i00, i00 + 1, i00 + w, i00 + w + 1)
        self.cost = rng.random((16 * work, h, w), dtype=np.float32) / -0.1
        self.gathered = [np.empty((h * w, 4), np.float32) for _ in range(4)]
        self.warped, self.tmp = np.empty((h * w, 4), np.float32), np.empty((h * w, 4), np.float32)
        self.acc, self.over = np.empty((h * w, 3), np.float32), np.empty((h * w, 3), np.float32)
        self.prob, self.peak = np.empty_like(self.cost), np.empty((h, w), np.float32)

    def run(self) -> float:
        g00, g01, g10, g11 = self.gathered
        warped, tmp, acc, over = self.warped, self.tmp, self.acc, self.over
        acc.fill(0.0)
        for plane in self.planes:
            for out, index in zip(self.gathered, self.corners):
                np.take(plane, index, axis=0, out=out)
            np.subtract(g01, g00, out=tmp)  # top row: g00 + fx (g01 - g00)
            np.multiply(tmp, self.fx, out=tmp)
            np.add(g00, tmp, out=warped)
            np.subtract(g11, g10, out=tmp)  # bottom row, into g10
            np.multiply(tmp, self.fx, out=tmp)
            np.add(g10, tmp, out=g10)
            np.subtract(g10, warped, out=tmp)  # between the rows: top + fy (bottom - top)
            np.multiply(tmp, self.fy, out=tmp)
            np.add(warped, tmp, out=warped)
            alpha = warped[:, 3:4]
            np.subtract(warped[:, :3], acc, out=over)  # acc + alpha (rgb - acc)
            np.multiply(over, alpha, out=over)
            np.add(acc, over, out=acc)
        np.max(self.cost, axis=0, out=self.peak)
        np.subtract(self.cost, self.peak, out=self.prob)
        np.exp(self.prob, out=self.prob)
        np.sum(self.prob, axis=0, out=self.peak)
        np.divide(self.prob, self.peak, out=self.prob)
        return float(acc.sum()) + float(self.prob.sum())


def kernel_seconds(repeats: int = REPEATS, work: int = 4) -> float:
    """The kernel's median CPU seconds on the calling thread (``time.thread_time``: the other threads of a server
    process, a job running beside it, do not count)."""
    kernel = _Kernel(work)
    kernel.run()  # warm-up: first touch of the buffers
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.thread_time()
        kernel.run()
        times.append(time.thread_time() - t0)
    return float(np.median(times))


def _read_history(path: Path) -> list[dict]:
    try:
        doc = json.loads(path.read_text())
        return [j for j in doc.get("jobs", []) if isinstance(j, dict) and float(j.get("ratio", 0)) > 0]
    except (OSError, ValueError, TypeError, AttributeError):
        return []  # no file yet, or a damaged one: start again


def from_history(now: float | None = None, path: Path | None = None) -> float | None:
    """The recency-weighted geometric mean of the recent jobs' ratios, or None without a recent job."""
    found = _history(now, path)
    return None if found is None else found[0]


def _history(now: float | None = None, path: Path | None = None) -> tuple[float, float] | None:
    """(the recency-weighted geometric mean of the recent jobs' ratios, the newest job's age in hours), or None."""
    now = time.time() if now is None else now
    weights, logs, ages = [], [], []
    for job in _read_history(path or state_dir() / FILE_NAME):
        age_h = max(0.0, (now - float(job.get("time", 0))) / 3600.0)  # (a clock a moment behind the file's)
        if age_h <= HISTORY_HOURS:
            weights.append(0.5 ** (age_h / HALF_LIFE_HOURS))
            logs.append(math.log(float(np.clip(float(job["ratio"]), *CLAMP))))
            ages.append(age_h)
    if not weights:
        return None
    return float(math.exp(np.average(logs, weights=weights))), min(ages)


def blend(history: float | None, newest_age_h: float, probe) -> float:
    """The history, leaning on the probe (called only when needed) as the history grows stale: weights
    ``0.5 ** (age / STALE_HOURS)`` and the rest, in logs. No history: the probe alone."""
    if history is None:
        return float(probe())
    w = 0.5 ** (newest_age_h / STALE_HOURS)
    if w > 0.95:  # a job finished minutes ago: it knows more than a 25 ms snapshot
        return float(history)
    return float(math.exp(w * math.log(history) + (1 - w) * math.log(float(probe()))))


def record(actual_seconds: float, model_seconds: float, path: Path | None = None) -> float | None:
    """Remember how a finished job's time compared with the model's at the reference speed (``model_seconds``:
    the estimate divided by its own slowness). Returns the ratio, or None when the job was too short to say."""
    if os.environ.get(ENV_OFF, "1").strip() == "0" or model_seconds < MIN_MODEL_SECONDS or actual_seconds <= 0:
        return None
    global _cached
    path = path or state_dir() / FILE_NAME
    ratio = float(np.clip(actual_seconds / model_seconds, *CLAMP))
    jobs = _read_history(path)[-(HISTORY_JOBS - 1) :] + [{"time": round(time.time(), 1), "ratio": round(ratio, 4)}]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")  # (a server's jobs: threads)
        tmp.write_text(json.dumps({"format": "vantage.machine_speed/1", "jobs": jobs}))
        os.replace(tmp, path)
    except OSError:
        return ratio  # a read-only home: the estimate just does not learn
    with _lock:
        _cached = None
    return ratio


def slowness(refresh: bool = False) -> float:
    """How many times the reference machine's seconds a job takes here now (1: as fitted; 1.4: 40 % slower):
    from the recent jobs and, as they grow stale, the probe (``blend``). Looked up at most once a minute
    (``CACHE_SECONDS``)."""
    global _cached
    if os.environ.get(ENV_OFF, "1").strip() == "0":
        return 1.0
    with _lock:
        now = time.monotonic()
        if _cached is not None and not refresh and now - _cached[0] < CACHE_SECONDS:
            return _cached[1]
        found = _history()
        factor = blend(
            None if found is None else found[0],
            0.0 if found is None else found[1],
            lambda: float(np.clip(kernel_seconds() / REFERENCE_SECONDS, *CLAMP)),
        )
        _cached = (now, factor)
        return factor
