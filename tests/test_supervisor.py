"""The supervisor of a job's process: a finished job stays finished even when its process is slow to exit."""

import subprocess
import sys
import time

from server.app import supervisor

LINGERS = (
    "import json, sys, time; sys.stdin.readline(); print(json.dumps(['done', {'ok': 1}]), flush=True); time.sleep(60)"
)


def test_a_done_job_whose_process_lingers_is_done_and_the_process_is_killed(monkeypatch):
    monkeypatch.setattr(supervisor, "EXIT_WAIT_S", 0.3)
    proc = subprocess.Popen([sys.executable, "-c", LINGERS], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    end = supervisor.supervise(proc, {"job": "x"}, control=lambda: None, progress=lambda s, f: None, grace_s=5)
    assert end.outcome == "done" and end.result == {"ok": 1} and end.error is None
    assert proc.returncode is not None and time.monotonic() - t0 < 20  # killed, not waited for the whole minute
