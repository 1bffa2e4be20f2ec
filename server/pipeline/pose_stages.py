"""Progress of the pose steps: one tqdm bar per stage on the real terminal and the caller's
``progress(stage, fraction)`` callback, the fraction over all stages.

A stage advances in steps (``update``: an image checked, a chunk of features extracted, an image registered). Between
two steps ``tick`` moves the bar and the fraction by a time-based estimate that approaches the next step and never
reaches it; ``hint`` (what COLMAP's log says, e.g. "global positioning done") narrows where in the stage that estimate
lies. Reported fractions never go backwards.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from tqdm import tqdm

Progress = Callable[[str, float], None]


class Stages:
    """The stages of one pose run (see the module docstring). ``show`` False: no bars, only the callback."""

    WEIGHTS = {"images": 0.03, "features": 0.3, "matching": 0.3, "mapping": 0.3, "quality": 0.07}
    CAP = 0.95  # a time-based estimate claims at most this share of the step it waits for
    DEFAULT_STAGE_S = 10.0  # expected seconds of a stage nobody gave an estimate for
    MIN_STEP = 1e-3  # a tick reports only when the overall fraction moved at least this much
    # set by start() and _new_window() (the current stage and the estimate's window)
    total: int
    count: int
    expected_s: float | None
    t_stage: float
    last_step: int
    _base: float
    _next: float
    _low: float
    _high: float
    _t_low: float
    current: float

    def __init__(
        self,
        progress: Progress | None,
        weights: dict | None = None,
        show: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.progress = progress
        self.weights = weights or self.WEIGHTS
        self.clock = clock
        self.done = 0.0
        self.bar: tqdm | None = None
        self.stage: str | None = None
        self.reported = 0.0
        self.term = None
        if show:
            try:  # (fd 2 as it is now: before any log capture redirects it)
                self.term = os.fdopen(os.dup(2), "w", buffering=1)
            except OSError:
                self.term = None

    def start(self, stage: str, total: int, desc: str, expected_s: float | None = None) -> None:
        """A new stage of ``total`` steps; ``expected_s``: roughly how long it takes (for the estimate)."""
        from tqdm import tqdm

        self.finish()
        self.stage, self.total, self.count = stage, max(int(total), 1), 0
        self.expected_s = expected_s
        self.t_stage = self.clock()
        self.last_step = 1
        self._new_window()
        self.bar = tqdm(
            total=self.total,
            desc=desc,
            file=self.term or sys.stderr,
            leave=True,
            disable=self.term is None,
            dynamic_ncols=True,
        )
        self._report()

    def update(self, n: int = 1) -> None:
        """``n`` steps of the current stage done."""
        if self.stage is None:
            return
        self.count = min(self.count + n, self.total)
        self.last_step = max(1, int(n))
        self._new_window()
        self._draw()
        self._report()

    def hint(self, low: float, high: float | None = None) -> None:
        """The current stage is at least ``low`` done (fractions of the stage), and at most ``high`` until the next
        step or hint; both kept below the next step."""
        if self.stage is None:
            return
        top = self._base + self.CAP * (self._next - self._base)
        low = min(max(low, self._low, self._base), top)
        high = min(max(high if high is not None else top, low), top)
        self._low, self._high, self._t_low = low, high, self.clock()
        self.current = max(self.current, low)
        self._draw()
        self._report(tick=True)

    def tick(self) -> None:
        """Move by the time-based estimate (call it often while waiting for a step)."""
        if self.stage is None:
            return
        now = self.clock()
        if self.count:
            stage_s = (now - self.t_stage) * self.total / self.count
        else:
            stage_s = self.expected_s or self.DEFAULT_STAGE_S
        tau = max(1e-3, stage_s * (self._high - self._low))
        estimate = self._low + (self._high - self._low) * (1.0 - math.exp(-(now - self._t_low) / tau))
        if estimate > self.current:
            self.current = estimate
            self._draw()
            self._report(tick=True)

    def finish(self) -> None:
        if self.bar is not None:
            self.bar.n = self.total
            self.bar.refresh()
            self.bar.close()
            if self.stage is not None:  # (always: start() made the bar)
                self.done += self.weights.get(self.stage, 0.0)
            self.bar = None

    def close(self) -> None:
        self.finish()
        if self.progress is not None:
            self.progress("done", 1.0)
        if self.term is not None:
            with contextlib.suppress(Exception):
                self.term.close()
            self.term = None

    # ------------------------------------------------------------ internals

    def _new_window(self) -> None:
        """After a step: the estimate runs from this step towards (not to) the next one."""
        self._base = self.count / self.total
        self._next = min(1.0, (self.count + min(self.last_step, self.total - self.count)) / self.total)
        self._low = self._base
        self._high = self._base + self.CAP * (self._next - self._base)
        self._t_low = self.clock()
        self.current = self._base

    def _draw(self) -> None:
        if self.bar is not None and not self.bar.disable:
            shown = round(self.current * self.total, 2)
            self.bar.n = shown if shown > self.count else self.count
            self.bar.refresh()

    def _report(self, tick: bool = False) -> None:
        if self.progress is None or self.stage is None:
            return
        w = self.weights.get(self.stage, 0.0)
        fraction = max(self.reported, min(1.0, self.done + w * self.current))
        if tick and fraction - self.reported < self.MIN_STEP:
            return
        self.reported = fraction
        self.progress(self.stage, fraction)
