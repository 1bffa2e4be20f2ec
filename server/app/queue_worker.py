"""One queued job on a `vantage worker`: claim it, run the pipeline in a child process, heartbeat, commit its end.

The message is JSON and names ids, never code or paths outside the data folder: the function to run and the
machine's resources are the worker's own settings. Each attempt writes into its own folder,
``jobs/<job>/attempts/<token>/``; only the attempt that still holds the job may commit, and the server renames the
committed folder to ``result/`` (so a killed run and its re-run never share a folder, and ``result/`` only ever
appears whole).
"""

from __future__ import annotations

import json
import logging
import os
import re
import secrets
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from server.app.claims import MAX_ATTEMPTS, JobClaims
from server.app.jobs import scrub_results
from server.app.storage import atomic_write_text, is_id
from server.pipeline.threads import child_thread_env
from server.app.supervisor import ABANDON, CANCEL, GO_ON, start_pipeline_process, supervise
from server.app.taskqueue import MESSAGE_FORMAT, unreachable_errors
from server.errors import VantageError

log = logging.getLogger("vantage.worker")

_INPUT = re.compile(r"input(/images|/video\.[A-Za-z0-9]{1,8})?")


class BadMessage(ValueError):
    """A message this worker will not run (malformed, or naming something outside the data folder)."""


@dataclass
class JobMessage:
    job: str
    session: str
    input: str  # relative to the job folder
    options: dict
    bad_options: str | None = None  # why the options were refused (the job fails with it: nothing is dropped)

    @classmethod
    def parse(cls, doc) -> "JobMessage":
        """The message's ids, input and options. The options are checked by the one validation every job path uses
        (``options.job_options`` at the queue's scope: plain values only; paths, models and memory are the worker's
        own): an unknown or out-of-range option fails the job, naming it."""
        from server.pipeline.options import QUEUE, job_options

        if not isinstance(doc, dict) or doc.get("format") != MESSAGE_FORMAT:
            raise BadMessage(f"not a {MESSAGE_FORMAT} message")
        job, session, input_ = doc.get("job"), doc.get("session"), doc.get("input")
        if not isinstance(job, str) or not is_id(job) or not isinstance(session, str) or not is_id(session):
            raise BadMessage("job and session must be server ids")
        if not isinstance(input_, str) or not _INPUT.fullmatch(input_):
            raise BadMessage("input must be the job folder's input, input/images or input/video.EXT")
        try:
            return cls(job, session, input_, job_options(doc.get("options") or {}, QUEUE))
        except VantageError as exc:
            return cls(job, session, input_, {}, bad_options=str(exc))


@dataclass
class WorkerContext:
    """What a worker brings to every job: its data folder, name, pipeline and resources."""

    data: Path
    name: str
    claims: JobClaims
    function: str = "server.pipeline.recommend:run_recommendation"
    options: dict = field(default_factory=dict)  # the worker's own: aesthetic_model, memory_gb, device, ...
    threads: int | None = None
    lease_s: float = 30.0
    nice: int = 10
    cancel_grace_s: float = 10.0
    max_attempts: int = MAX_ATTEMPTS
    stopping: threading.Event = field(default_factory=threading.Event)

    def job_dir(self, m: JobMessage) -> Path:
        return self.data / "sessions" / m.session / "jobs" / m.job


def _until_reachable(ctx: WorkerContext, what: str, fn):
    """``fn()``, retried while Redis is unreachable (a job's claim and end must not be lost to an outage)."""
    delay = 0.5
    while True:
        try:
            return fn()
        except unreachable_errors() as exc:
            if ctx.stopping.is_set():
                raise
            log.warning("%s: the queue is unreachable (%s); retrying in %.0f s", what, exc, delay)
            time.sleep(delay)
            delay = min(10.0, delay * 2)


def run_job(doc, ctx: WorkerContext) -> str:
    """Run one delivery of a job. -> ``done``/``failed``/``cancelled`` (committed), ``retry`` (the caller queues
    it again through Celery), or why it was dropped (``refused``, ``leased``, ``finished``, ``lost``, ...)."""
    try:
        m = JobMessage.parse(doc)
    except BadMessage as exc:
        log.error("refused a message: %s", exc)
        return "refused"
    token = secrets.token_hex(8)
    claim = _until_reachable(
        ctx, f"claiming job {m.job}", lambda: ctx.claims.claim(m.job, ctx.name, token, ctx.lease_s, ctx.max_attempts)
    )
    if claim.outcome != "claimed":
        log.info(
            "job %s: not run here (%s)",
            m.job,
            {
                "leased": "a re-delivered copy: another worker holds its lease",
                "finished": "it has already ended",
                "unknown": "the server does not know it",
                "cancelled": "cancelled before it started",
                "exhausted": f"failed after {ctx.max_attempts} attempts",
            }.get(claim.outcome, claim.outcome),
        )
        return claim.outcome
    log.info("job %s: attempt %d of %d on %s", m.job, claim.attempt, ctx.max_attempts, ctx.name)
    if m.bad_options is not None:  # the same message fails the same way on every worker: no retry
        log.error("job %s: %s", m.job, m.bad_options)
        _until_reachable(
            ctx, f"failing job {m.job}", lambda: ctx.claims.finish(m.job, token, "failed", error=m.bad_options)
        )
        return "failed"
    job_dir = ctx.job_dir(m)
    if not (job_dir / m.input).exists():  # this worker's --data is not the server's folder: another worker may do
        reason = (
            f"the job's input is not in the data folder of worker {ctx.name} (is its --data the server's data "
            "folder, shared?)"
        )
        log.error("job %s: %s", m.job, reason)
        return _until_reachable(
            ctx, f"failing job {m.job}", lambda: ctx.claims.fail_attempt(m.job, token, reason, ctx.max_attempts)
        )
    attempt_dir = job_dir / "attempts" / token
    outcome, error, unexpected = _run_child(m, ctx, token, job_dir, attempt_dir)
    if outcome == "lost":
        shutil.rmtree(attempt_dir, ignore_errors=True)
        log.warning("job %s: another attempt took it over; this attempt's output is dropped", m.job)
        return "lost"
    if outcome == "done":
        scrub_results(attempt_dir, job_dir, ctx.data)
        committed = _until_reachable(
            ctx, f"finishing job {m.job}", lambda: ctx.claims.finish(m.job, token, "done", result=f"attempts/{token}")
        )
        if not committed:
            shutil.rmtree(attempt_dir, ignore_errors=True)
            return "lost"
        log.info("job %s: done", m.job)
        return "done"
    shutil.rmtree(attempt_dir, ignore_errors=True)
    if outcome == "failed" and unexpected:
        result = _until_reachable(
            ctx, f"failing job {m.job}", lambda: ctx.claims.fail_attempt(m.job, token, error, ctx.max_attempts)
        )
        log.warning("job %s: attempt %d failed (%s): %s", m.job, claim.attempt, error, result)
        return result
    _until_reachable(ctx, f"finishing job {m.job}", lambda: ctx.claims.finish(m.job, token, outcome, error=error))
    log.info("job %s: %s%s", m.job, outcome, f" ({error})" if error else "")
    return outcome


def _run_child(m: JobMessage, ctx: WorkerContext, token: str, job_dir: Path, attempt_dir: Path):
    """The pipeline in ``python -m server.app.worker`` with the heartbeat beside it. -> (outcome, error, unexpected)."""
    attempt_dir.mkdir(parents=True, exist_ok=True)
    spec = {
        "function": ctx.function,
        "input": str(job_dir / m.input),
        "out_dir": str(attempt_dir),
        "options": {
            **m.options,
            "cache_dir": str(ctx.data / "sessions" / m.session / "cache"),
            "show_progress": False,
            **ctx.options,
        },
        "nice": ctx.nice,
    }
    env = {"VANTAGE_PARENT_PID": str(os.getpid())}
    if ctx.threads:
        env.update(child_thread_env(ctx.threads))
    proc = start_pipeline_process(job_dir, env)

    def progress(stage: str, fraction: float) -> None:
        try:
            ctx.claims.progress(m.job, token, stage, fraction)
        except unreachable_errors():
            pass  # progress is best-effort

    end = supervise(proc, spec, control=_Heartbeat(m, ctx, token), progress=progress, grace_s=ctx.cancel_grace_s)
    outcome, error, unexpected, result = end.outcome, end.error, end.unexpected, end.result
    if ctx.stopping.is_set() and outcome == "cancelled" and not _cancel_asked(ctx, m.job, token):
        # the worker is being stopped, not the job: another worker runs it again
        return "failed", f"the worker running it ({ctx.name}) was stopped", True
    if outcome == "done" and not (attempt_dir / "result.json").exists():
        if result is None:
            return "failed", "the pipeline wrote no result.json", True
        atomic_write_text(attempt_dir / "result.json", json.dumps(result))
    return outcome, error, unexpected


class _Heartbeat:
    """The queue's ``control`` hook for `supervise`: it renews the job's lease (at least once a second), and the
    claim answers whether a cancel was asked (-> CANCEL) or another attempt holds the job now (-> ABANDON); a
    stopping worker asks its job to stop too."""

    def __init__(self, m: JobMessage, ctx: WorkerContext, token: str):
        self.m, self.ctx, self.token = m, ctx, token
        self.beat = min(1.0, ctx.lease_s / 4)  # the heartbeat also brings a cancel: at least once a second
        self.last = time.monotonic()
        self.cancel = False

    def __call__(self) -> str | None:
        now = time.monotonic()
        if now - self.last >= self.beat:
            self.last = now
            try:
                held = self.ctx.claims.renew(self.m.job, self.token, self.ctx.lease_s)
            except unreachable_errors() as exc:
                held = 0  # keep working: the commit waits for Redis; if another took over, it will not commit
                log.warning("job %s: heartbeat not sent (%s)", self.m.job, exc)
            if held < 0:
                return ABANDON
            if held == 1:
                self.cancel = True
        if self.ctx.stopping.is_set():
            self.cancel = True
        return CANCEL if self.cancel else GO_ON


def _cancel_asked(ctx: WorkerContext, job_id: str, token: str) -> bool:
    try:
        return ctx.claims.renew(job_id, token, ctx.lease_s) == 1
    except unreachable_errors():
        return False
