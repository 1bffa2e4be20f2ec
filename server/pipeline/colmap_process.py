"""pycolmap's long calls (feature extraction, matching, mapping) are single C++ calls without a way to stop them: run
them in a child process that can be stopped, and follow its progress from here.

``with ChildProcess("module:function") as child: ... child.run(job, stages=..., cancel=..., log=...)`` starts one
child (multiprocessing's "spawn" context: a fresh interpreter, never a fork of a process with pycolmap's and OpenCV's
threads) when the block opens, so its imports overlap whatever the caller does next; ``run`` hands it the job and
calls ``function(job, stages=relay)`` there. The parent polls every ``POLL_S``: it replays the child's stage events on
its own `Stages` (bars and the progress callback stay in this process), moves the estimate between them (time, and
hints read from COLMAP's log), and checks ``cancel()``. A cancel (or any exception here, Ctrl-C included) kills
the child (SIGKILL: it has no handler, so a SIGTERM would run no cleanup either, and in one full test run a SIGTERM
went unheeded until a 2 s grace ran out) and discards its result; `server.errors.Cancelled` is raised. The child
dies with its parent (Linux PR_SET_PDEATHSIG), so a killed job leaves no pycolmap process running on behind it.
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import os
import pickle
import re
import signal
import sys
import threading
import traceback
import types
from pathlib import Path
from typing import Callable, Final

from server.errors import Cancelled, VantageError

POLL_S = 0.2  # how often the parent looks at the child, the log and cancel()
EXIT_WAIT_S = 10.0  # a child that sent its result exits within this (else it is stopped)
CONTEXT: Final = "spawn"
_START_LOCK = threading.Lock()

# (regex on a line of COLMAP's log, fraction of the stage: a number or a function of the match) per stage
MarkerFraction = float | Callable[[re.Match[str]], float]
Markers = dict[str, list[tuple[str, MarkerFraction]]]


class Relay:
    """The child's side of `server.pipeline.pose_stages.Stages`: every call goes to the parent."""

    def __init__(self, conn, log: Path | None):
        self.conn = conn
        self.log = Path(log) if log is not None else None

    def start(self, stage: str, total: int, desc: str, expected_s: float | None = None) -> None:
        offset = self.log.stat().st_size if self.log is not None and self.log.exists() else 0
        self.conn.send(("start", stage, total, desc, expected_s, offset))

    def update(self, n: int = 1) -> None:
        self.conn.send(("update", n))

    def hint(self, low: float, high: float | None = None) -> None:
        self.conn.send(("hint", low, high))


class LogWatch:
    """Hints from COLMAP's log for the stages ``markers`` lists: the furthest marker seen since the stage began is
    the estimate's floor, the next listed fraction above it its ceiling."""

    def __init__(self, path: Path | None, markers: Markers | None):
        self.path = Path(path) if path is not None else None
        self.markers = {stage: [(re.compile(rx), f) for rx, f in items] for stage, items in (markers or {}).items()}
        self.pos = 0
        self.best = 0.0

    def stage_started(self, offset: int) -> None:
        self.pos = max(self.pos, int(offset))
        self.best = 0.0

    def poll(self, stages) -> None:
        items = self.markers.get(stages.stage or "")
        if self.path is None or not items:
            return
        try:
            with open(self.path, "rb") as f:
                f.seek(self.pos)
                chunk = f.read()
        except OSError:
            return
        end = chunk.rfind(b"\n")
        if end < 0:
            return
        self.pos += end + 1
        best = self.best
        for line in chunk[:end].decode("utf-8", "replace").splitlines():
            for rx, fraction in items:
                m = rx.search(line)
                if m:
                    best = max(best, float(fraction(m) if callable(fraction) else fraction))
        if best > self.best:
            self.best = best
            above = [f for _, f in items if not callable(f) and f > best]
            stages.hint(best, min(above) if above else None)


class ChildProcess:
    """One child process running ``target`` ("module:function"); see the module docstring."""

    def __init__(self, target: str):
        self.target = target
        ctx = multiprocessing.get_context(CONTEXT)
        self.conn, child_conn = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(
            target=_child_main, args=(child_conn, os.getpid(), target), daemon=True, name="vantage-colmap"
        )
        self._child_conn = child_conn
        self._result_seen = False

    def __enter__(self) -> "ChildProcess":
        with _main_left_out():
            self.proc.start()
        self._child_conn.close()  # (the child's end: its exit then reads as EOF here)
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def run(
        self,
        job,
        *,
        stages,
        cancel: Callable[[], bool] | None = None,
        log: Path | None = None,
        markers: Markers | None = None,
    ):
        """``target(job, stages=relay)`` in the child; returns its result or raises its exception here."""
        check_cancel(cancel)
        self.conn.send(("run", job, str(log) if log is not None else None))
        watch = LogWatch(log, markers)
        while True:
            check_cancel(cancel)
            if self.conn.poll(POLL_S):
                while True:  # everything the child sent so far, in order
                    try:
                        message = self.conn.recv()
                    except EOFError:
                        raise VantageError(self._death_message(log)) from None
                    kind = message[0]
                    if kind in ("result", "error"):
                        self._result_seen = True  # (the child exits now: wait for it rather than stop it)
                        if kind == "error":
                            raise message[1]
                        return message[1]
                    if kind == "start":
                        watch.stage_started(message[5])
                        stages.start(*message[1:5])
                    elif kind == "update":
                        stages.update(message[1])
                    elif kind == "hint":
                        stages.hint(message[1], message[2])
                    if not self.conn.poll(0):
                        break
            elif not self.proc.is_alive():
                raise VantageError(self._death_message(log))
            watch.poll(stages)
            stages.tick()

    def stop(self) -> None:
        """End the child (at once unless it already sent its result and is exiting) and close the pipe."""
        proc = self.proc
        if proc.pid is not None:
            with contextlib.suppress(Exception):
                proc.join(EXIT_WAIT_S if self._result_seen else 0)
            if proc.is_alive():
                proc.kill()
                proc.join()
            with contextlib.suppress(Exception):
                proc.close()
        with contextlib.suppress(OSError):
            self.conn.close()
        with contextlib.suppress(OSError):
            self._child_conn.close()

    def _death_message(self, log: Path | None) -> str:
        self.proc.join(1.0)
        code = self.proc.exitcode
        how = f"was killed by signal {-code}" if code is not None and code < 0 else f"exited with code {code}"
        where = f"; see {log}" if log is not None else ""
        hint = " (out of memory? try a smaller --max-size)" if code == -signal.SIGKILL else ""
        return f"the pycolmap process {how} before it finished{hint}{where}"


@contextlib.contextmanager
def _main_left_out():
    """While a child starts: a bare ``__main__``, so that "spawn" does not run the caller's main script again in the
    child (the child needs only this package; an unguarded script would otherwise start itself over, and the
    child's start would pay for importing whatever the script imports)."""
    with _START_LOCK:
        main = sys.modules.get("__main__")
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            yield
        finally:
            if main is not None:
                sys.modules["__main__"] = main


def check_cancel(cancel: Callable[[], bool] | None) -> None:
    if cancel is not None and cancel():  # (a cancel() that raises Cancelled itself works too)
        raise Cancelled("structure from motion was cancelled")


# ---------------------------------------------------------------- in the child


def die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this process when the one that started it dies (PR_SET_PDEATHSIG)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # it died before the call above
        os._exit(1)


def _child_main(conn, parent_pid: int, target: str) -> None:
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops this process
    try:
        import pycolmap  # noqa: F401  (the slow import, while the parent still prepares the job)

        module, _, name = target.partition(":")
        function = getattr(importlib.import_module(module), name)
        message = conn.recv()
    except (EOFError, OSError):
        return  # the parent went away before it sent a job
    try:
        _, job, log = message
        result = function(job, stages=Relay(conn, log))
        conn.send(("result", result))
    except BaseException as exc:
        conn.send(("error", _portable(exc)))
    finally:
        conn.close()


def _portable(exc: BaseException) -> BaseException:
    """The exception as it can cross the pipe: itself when it pickles (an unexpected one with its traceback as a
    note), else a RuntimeError saying what it was."""
    if not isinstance(exc, VantageError):
        with contextlib.suppress(Exception):
            exc.add_note("in the pycolmap process:\n" + "".join(traceback.format_exception(exc)).rstrip())
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")
