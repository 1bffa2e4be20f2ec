"""The parent's side of a job's child process (``python -m server.app.worker``), shared by the local job pool
(jobs.py) and the queue worker (queue_worker.py): start it in the job folder, send it the job spec and a cancel, read
its JSON-line messages, and end it. What the messages mean for a job is each backend's own business."""
from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path


class WorkerProcess:
    """One running child. ``messages`` yields each decoded line, then None once its output ends."""

    def __init__(self, job_dir: Path, env: dict[str, str] | None = None):
        full_env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # the worker imports server.* even from a bare checkout
        full_env["PYTHONPATH"] = os.pathsep.join(p for p in (root, full_env.get("PYTHONPATH")) if p)
        full_env.update(env or {})
        self.proc = subprocess.Popen([sys.executable, "-m", "server.app.worker"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=full_env, cwd=str(job_dir))
        stdin, stdout = self.proc.stdin, self.proc.stdout
        assert stdin is not None and stdout is not None  # (pipes)
        self._stdin = stdin
        self.messages: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, args=(stdout,), daemon=True).start()

    def _read(self, stdout) -> None:
        for line in stdout:
            try:
                self.messages.put(json.loads(line))
            except json.JSONDecodeError:
                pass
        self.messages.put(None)

    def _send(self, text: str) -> None:
        try:
            self._stdin.write(text)
            self._stdin.flush()
        except OSError:
            pass  # the child died: its end of output says so

    def send_spec(self, spec: dict) -> None:
        self._send(json.dumps(spec) + "\n")

    def cancel(self) -> None:
        self._send("cancel\n")

    def kill(self) -> None:
        self.proc.kill()

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode

    def reap(self) -> None:
        """After its output ended: wait for it to exit (5 s), else kill it."""
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()

    def close(self) -> None:
        """Close its input (a child still running exits on that), wait 5 s, then kill it."""
        try:
            self._stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(1)
