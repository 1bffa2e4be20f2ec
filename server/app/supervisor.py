"""The loop that runs one job's pipeline process (``python -m server.app.worker``) to its end, for the local pool
(`server.app.jobs`) and the queue worker (`server.app.queue_worker`) alike.

It hands the process its spec, reads its messages (`server.app.worker` documents them), turns the pipeline's
(stage, fraction) into the job's overall fraction, passes a cancel down the process's stdin and kills it when it has
not stopped after the grace period, and notices a process that ended without a final message. Two hooks say what
differs between the backends: ``control()`` (where a cancel comes from: the pool's cancel set; the queue's heartbeat,
which can also say that another worker took the job over) and ``progress(stage, fraction)`` (where progress goes: the
jobs table; the claim in Redis), called at most every ``PROGRESS_EVERY_S``.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable

from server.pipeline.context import STAGES
from server.pipeline.context import overall_fraction as context_overall_fraction

log = logging.getLogger("vantage.supervisor")

# the pipeline's one stage list and its weights (server.pipeline.context.STAGES; the CLI's bar uses the same)
STAGE_WEIGHTS = dict(STAGES)
PROGRESS_EVERY_S = 0.25
POLL_S = 0.2
EXIT_WAIT_S = 5.0  # after its last message the process has this long to exit before it is killed
KILL_WAIT_S = 30.0  # and this long to be gone after SIGKILL (a large process is torn down slowly on a busy machine)

# what control() returns
GO_ON = None
CANCEL = "cancel"  # ask the pipeline to stop (killed after the grace period)
ABANDON = "abandon"  # kill it now: the job is no longer this process's (outcome "lost")


def overall_fraction(stage: str, fraction: float, previous: float) -> float:
    """Overall progress from the pipeline's (stage, fraction-of-stage) (``context.overall_fraction``); never goes
    backwards, and stays below 1 until the job is done."""
    return max(previous, min(0.99, context_overall_fraction(stage, fraction, previous)))


@dataclass
class Ending:
    """How the pipeline process ended."""

    outcome: str | None = None  # done | failed | cancelled | lost
    error: str | None = None
    unexpected: bool = False  # a failure that a retry may not meet (a crash, not a reasoned VantageError)
    result: dict | None = None  # the result document the process sent with "done"
    stage: str = "starting"  # the last stage and overall fraction it reported
    fraction: float = 0.0


def start_pipeline_process(cwd: Path, env_extra: dict | None = None) -> subprocess.Popen:
    """``python -m server.app.worker`` in ``cwd``, importing this checkout's ``server`` package."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])  # the worker imports server.* even from a bare checkout
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    env.update(env_extra or {})
    return subprocess.Popen(
        [sys.executable, "-m", "server.app.worker"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=str(cwd),
    )


def supervise(
    proc: subprocess.Popen,
    spec: dict,
    *,
    control: Callable[[], str | None],
    progress: Callable[[str, float], None],
    grace_s: float,
) -> Ending:
    """Run the job ``spec`` in ``proc`` (from `start_pipeline_process`) to its end; the process has exited (or
    was killed) when this returns."""
    stdin, stdout = _pipes(proc)
    messages = _messages(stdout)
    end = Ending()
    cancel_sent, last_write = 0.0, 0.0
    try:
        _send(stdin, json.dumps(spec))
        while end.outcome is None:
            wish = control()
            if wish == ABANDON:
                proc.kill()
                end.outcome = "lost"
                break
            if wish == CANCEL and not cancel_sent:
                _send(stdin, "cancel")
                cancel_sent = time.monotonic()
            if cancel_sent and time.monotonic() - cancel_sent > grace_s:
                proc.kill()
                end.outcome = "cancelled"
                break
            try:
                message = messages.get(timeout=POLL_S)
            except queue.Empty:
                continue
            if message is None:  # its stdout closed: the process ended
                _wait_or_kill(proc)
                if cancel_sent:
                    end.outcome = "cancelled"
                else:
                    end.outcome, end.unexpected = "failed", True
                    end.error = f"the job's process exited unexpectedly (exit code {proc.returncode})"
                break
            kind = message[0] if isinstance(message, list) and message else None
            if kind == "progress":
                end.stage = str(message[1])[:80]
                end.fraction = overall_fraction(end.stage, min(1.0, max(0.0, float(message[2]))), end.fraction)
                now = time.monotonic()
                if now - last_write > PROGRESS_EVERY_S:
                    last_write = now
                    progress(end.stage, end.fraction)
            elif kind == "done":
                end.outcome, end.result = "done", message[1]
            elif kind == "cancelled":
                end.outcome = "cancelled"
            elif kind == "failed":
                end.outcome, end.error = "failed", str(message[1])
                end.unexpected = len(message) > 2 and message[2] == "unexpected"
    finally:
        try:
            stdin.close()
        except OSError:
            pass
        _wait_or_kill(proc)
    return end


def _pipes(proc: subprocess.Popen) -> tuple[IO[str], IO[str]]:
    """The process's (stdin, stdout); both must be pipes (`start_pipeline_process` makes them so)."""
    if proc.stdin is None or proc.stdout is None:
        raise ValueError("supervise() needs a process started with stdin=PIPE and stdout=PIPE (start_pipeline_process)")
    return proc.stdin, proc.stdout


def _messages(stdout: IO[str]) -> queue.Queue:
    """The process's JSON lines (from its ``stdout``) as they come (None at its end), read by a thread."""
    messages: queue.Queue = queue.Queue()

    def read() -> None:
        for line in stdout:
            try:
                messages.put(json.loads(line))
            except json.JSONDecodeError:
                pass
        messages.put(None)

    threading.Thread(target=read, daemon=True).start()
    return messages


def _send(stdin: IO[str], line: str) -> None:
    """One line to the process's ``stdin``."""
    try:
        stdin.write(line + "\n")
        stdin.flush()
    except OSError:
        pass  # the process died: the end of its stdout says so


def _wait_or_kill(proc: subprocess.Popen) -> None:
    """Wait for the process to exit, killing it after EXIT_WAIT_S; never raises. A pipeline that has sent its result
    may take long to tear down on a busy machine (a CI run saw one outlive its 5 s and then 1 s more after SIGKILL,
    and the finished job was reported failed); its outcome stands, and a process still there after KILL_WAIT_S is
    left to a reaper thread."""
    try:
        proc.wait(EXIT_WAIT_S)
        return
    except subprocess.TimeoutExpired:
        proc.kill()
    try:
        proc.wait(KILL_WAIT_S)
    except subprocess.TimeoutExpired:
        log.warning("the job's process %d is still there %.0f s after SIGKILL; reaping it later", proc.pid, KILL_WAIT_S)
        threading.Thread(target=proc.wait, daemon=True).start()
