"""What runs inside a job's own process: the pipeline, with progress and cancellation over pipes.

``python -m server.app.worker`` reads the job spec as the first line of stdin (JSON); a later line "cancel" asks
it to stop (so does the end of stdin: the process that started it went away). It writes one JSON message per line
to the stdout it was given: ["progress", stage, fraction], ["done", result], ["failed", message] (the pipeline
explained why: the same input fails the same way), ["failed", message, "unexpected"] (an error that a retry may not
meet) or ["cancelled"]; anything the pipeline prints goes to stderr.
A separate, lower-priority process keeps the pipeline's CPU work from stalling the server's request threads.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import threading
import time
import traceback


def load_callable(dotted: str):
    module_name, _, attr = dotted.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def accepted_options(function, options: dict) -> dict:
    """The job's options, checked against the configuration tree (``options.job_options``, the server's scope: the
    process was given its paths and models by the server or the worker itself): an unknown option is an error naming
    it, never dropped. ``function`` (the pipeline, or a plug-in one) takes them as keyword arguments."""
    from server.pipeline.options import SERVER, job_options

    return job_options(options, SERVER)


def die_with_parent() -> None:
    """Linux: SIGKILL this process when the one that started it dies (a SIGKILLed `vantage worker` leaves no
    pipeline running on behind it; the end of stdin would stop it too, but only at the pipeline's next check)."""
    parent = int(os.environ.get("VANTAGE_PARENT_PID", "0") or 0)
    if not parent or not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before the call above
        os._exit(1)


def main() -> int:
    die_with_parent()
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # the pipeline's prints must not corrupt the message stream
    sys.stdout = sys.stderr
    spec = json.loads(sys.stdin.readline())
    try:
        os.nice(int(spec.get("nice", 10)))
    except OSError:
        pass
    lock = threading.Lock()
    cancelled = threading.Event()
    last = [0.0]

    def send(*message) -> None:
        with lock:
            out.write(json.dumps(list(message), default=str) + "\n")
            out.flush()

    def listen() -> None:
        for line in sys.stdin:
            if line.strip() == "cancel":
                cancelled.set()
        cancelled.set()  # the server went away: stop

    threading.Thread(target=listen, daemon=True).start()

    def progress(stage: str, fraction: float) -> None:
        now = time.monotonic()
        if now - last[0] >= 0.1 or fraction >= 1.0:
            last[0] = now
            send("progress", str(stage), float(fraction))

    from server.errors import VantageError

    try:
        try:
            function = load_callable(spec["function"])
        except (ImportError, AttributeError) as exc:
            send("failed", f"the recommendation pipeline is not available in this build ({exc})")
            return 1
        options = accepted_options(function, spec.get("options", {}))  # (a VantageError naming a bad one)
        progress("starting", 0.0)
        result = function(spec["input"], spec["out_dir"], progress=progress, cancel=cancelled.is_set, **options)
        if cancelled.is_set():
            send("cancelled")
            return 1
        send("done", result if isinstance(result, dict) else None)
        return 0
    except BaseException as exc:  # report every failure to the server, then exit
        if type(exc).__name__ == "Cancelled" or cancelled.is_set():
            send("cancelled")
        elif isinstance(exc, VantageError):
            send("failed", str(exc))
        else:
            traceback.print_exc(file=sys.stderr)
            send("failed", f"{type(exc).__name__}: {exc}", "unexpected")
        return 1


if __name__ == "__main__":
    sys.exit(main())
