"""One run's context, handed to every step: weighted progress over one stage list, cancellation, a logger.

``STAGES`` is the one list of a recommendation's stages with their share of the whole job (roughly, on a CPU), in
the order they run. The CLI's bar (``ProgressBar``) and the server's jobs table (``server.app.jobs``) both turn a
step's ``(stage, fraction of the stage)`` into the same overall fraction (``overall_fraction``), which never goes
backwards.

A step reports with ``context.report(stage, fraction)``, checks ``context.check_cancel()`` (raising
``server.errors.Cancelled``) between units of work, logs to ``context.log`` (``vantage.*`` loggers) and says what
the user should read with ``context.notify(line)``. A step that takes the pair of callables instead (structure from
motion: ``estimate_poses(..., progress=, cancel=)``) gets ``context.progress_for("poses")`` and
``context.cancelled``. Progress bars exist only at the edges: the CLI subscribes a ``ProgressBar`` as a sink; no
step ever sees one.
"""

from __future__ import annotations

import logging
import sys
import threading
from typing import Any, Callable

from server.errors import Cancelled

Progress = Callable[[str, float], None]
Sink = Callable[[str, float, float], None]  # (stage, fraction of the stage, overall fraction)

STAGES: tuple[tuple[str, float], ...] = (
    ("starting", 0.02),  # the server's job process starting
    ("poses", 0.13),  # the scene: poses (structure from motion for photos), depth bounds
    ("mpi", 0.30),  # the MPIs
    ("render", 0.20),  # every candidate rendered and scored once
    ("refine", 0.15),  # the local refinement around the best
    ("score", 0.15),  # the finalists under jitter, the decision, the report's photo scores
    ("report", 0.05),  # heat-map, contact sheet, report, result.json
)
STAGE_WEIGHTS: dict[str, float] = dict(STAGES)
LOGGER = "vantage.pipeline"


def overall_fraction(stage: str, fraction: float, previous: float = 0.0, stages=STAGES) -> float:
    """The whole run's fraction from ``(stage, fraction of that stage)``: the weights of the stages before it plus
    its own share; never below ``previous``. An unknown stage (a plug-in's own) leaves ``previous``."""
    names = [name for name, _ in stages]
    if stage not in names:
        return previous
    i = names.index(stage)
    total = sum(w for _, w in stages)
    done = sum(w for _, w in stages[:i])
    fraction = min(max(float(fraction), 0.0), 1.0)
    return max(previous, min(1.0, (done + stages[i][1] * fraction) / total))


class RunContext:
    """Progress, cancellation and logging for one run (see the module docstring).

    ``progress(stage, fraction)`` is the caller's callback (the server's job process sends it down its pipe);
    ``cancel()`` returning True asks the run to stop; ``notify(line)`` receives the lines a user should read (the
    cost estimate, cache notices); ``sinks`` receive ``(stage, fraction, overall)`` on every report (the CLI's bar).
    """

    def __init__(
        self,
        progress: Progress | None = None,
        cancel: Callable[[], bool] | None = None,
        *,
        notify: Callable[[str], None] | None = None,
        log: logging.Logger | None = None,
        sinks: list[Sink] | tuple = (),
        stages=STAGES,
    ):
        self._progress = progress
        self._cancel = cancel
        self._notify = notify
        self.log = log or logging.getLogger(LOGGER)
        self.sinks = list(sinks)
        self.stages = stages
        self.stage: str | None = None
        self.overall = 0.0
        self._lock = threading.Lock()

    # ---- progress

    def report(self, stage: str, fraction: float) -> None:
        """``stage`` is ``fraction`` done (clamped to 0..1)."""
        fraction = float(min(max(fraction, 0.0), 1.0))
        with self._lock:
            if stage != self.stage:
                self.log.debug("stage %s", stage)
            self.stage = stage
            self.overall = overall_fraction(stage, fraction, self.overall, self.stages)
            overall = self.overall
        for sink in self.sinks:
            sink(stage, fraction, overall)
        if self._progress is not None:
            self._progress(stage, fraction)

    def progress_for(self, stage: str) -> Progress:
        """A ``progress(step, fraction)`` callable for a sub-step that reports its own steps (structure from motion:
        features, matching, mapping, ...) with a fraction over all of them: reported as ``stage``, never backwards."""
        last = [0.0]

        def progress(step: str, fraction: float) -> None:
            fraction = max(last[0], float(min(max(fraction, 0.0), 1.0)))
            last[0] = fraction
            self.log.debug("%s: %s %.2f", stage, step, fraction)
            self.report(stage, fraction)

        return progress

    # ---- cancellation

    def cancelled(self) -> bool:
        """Whether the caller asked the run to stop (the ``cancel`` callable a sub-step takes)."""
        return bool(self._cancel is not None and self._cancel())

    def check_cancel(self) -> None:
        if self.cancelled():
            self.log.info("cancelled")
            raise Cancelled("the recommendation was cancelled")

    # ---- messages

    def notify(self, line: str) -> None:
        """A line the user should read (logged at INFO as well)."""
        self.log.info("%s", line)
        if self._notify is not None:
            self._notify(line)


class ProgressBar:
    """The CLI's progress bar (tqdm, on stderr): the run's overall weighted fraction in percent, the stage as its
    label. It appears at the first report with some progress (a run that fails at once prints only its error)."""

    def __init__(self, file=None, enabled: bool = True):
        self.file = file
        self.enabled = enabled
        self.bar: Any = None  # a tqdm bar once there is progress to show

    def __call__(self, stage: str, fraction: float, overall: float) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            if fraction <= 0.0:
                return
            from tqdm import tqdm

            self.bar = tqdm(
                total=100,
                unit="%",
                leave=False,
                file=self.file or sys.stderr,
                dynamic_ncols=True,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}",
            )
        if self.bar.desc != stage:
            self.bar.set_description_str(stage, refresh=False)
        self.bar.update(max(0, int(round(100 * overall)) - self.bar.n))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
