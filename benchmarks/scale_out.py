"""Scale-out: the same synthetic-scene jobs through the queue with 1, 2, ... `vantage worker`s, and through the local
backend (`vantage serve --workers 2`) beside them.

    python -m benchmarks.scale_out --jobs 6 --workers 1,2 [--kill] [--synthesis] [--views 6 --size 96x72]

Starts its own redis-server (a free loopback port, a temp folder), a `vantage serve --http --queue` per run and the
workers (each `--concurrency 1 --threads 1`: one thread for its math), makes one session of synthetic posed views
per job, then starts every job at once and times until the last ends. Prints one JSON object: ``seconds_by_workers``,
``speedup`` (fewest -> most workers), ``jobs_completed``, ``duplicates`` (a job completed by more than one attempt),
``lost`` (a job that did not end done), the local backend's time for the same jobs (``local_seconds``) and the
1-minute load average (the machine may be shared: other work weighs on every number). ``--kill`` adds a run with
the most workers in which one worker is SIGKILLed in the middle of a job.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

from server.pipeline.threads import child_thread_env

REPO = Path(__file__).resolve().parents[1]
ENV = {**child_thread_env(1), "PYTHONUNBUFFERED": "1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A child process whose output is collected; ``wait_for(text)`` until a line has it."""

    def __init__(self, cmd: list[str], env: dict | None = None):
        self.proc = subprocess.Popen(
            cmd,
            cwd=REPO,
            env={**os.environ, **ENV, **(env or {})},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.cmd = cmd
        self.lines: list[str] = []
        threading.Thread(target=self._collect, daemon=True).start()

    def _collect(self) -> None:
        assert self.proc.stdout is not None  # (a pipe)
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_for(self, pattern: str, timeout: float = 90) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise RuntimeError(f"{pattern!r} not seen:\n" + "".join(self.lines)[-3000:])

    def count(self, pattern: str) -> int:
        return len(re.findall(pattern, "".join(self.lines)))

    def stop(self, sig=signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


class Client:
    """One keep-alive HTTP connection (the front end caps new connections per address)."""

    def __init__(self, port: int):
        self.port, self.c = port, None

    def call(self, method, path, body=None, token=None, headers=None):
        h = dict(headers or {})
        if body is not None and not isinstance(body, bytes):
            body = json.dumps(body).encode()
            h["Content-Type"] = "application/json"
        if token:
            h["Authorization"] = f"Bearer {token}"
        for attempt in range(2):
            self.c = self.c or http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
            try:
                self.c.request(method, path, body=body, headers=h)
                r = self.c.getresponse()
                return r.status, json.loads(r.read() or b"null")
            except (http.client.HTTPException, OSError):
                self.c.close()
                self.c = None
                if attempt:
                    raise

    def session(self, uploads) -> dict:
        status, s = self.call("POST", "/api/v1/sessions", {})
        assert status == 201, s
        for image, meta in uploads:
            b = uuid.uuid4().hex
            body = (
                (
                    f'--{b}\r\nContent-Disposition: form-data; name="meta"\r\n\r\n{json.dumps(meta)}\r\n'
                    f'--{b}\r\nContent-Disposition: form-data; name="image"; filename="v.jpg"\r\n'
                    f"Content-Type: image/jpeg\r\n\r\n"
                ).encode()
                + image
                + f"\r\n--{b}--\r\n".encode()
            )
            status, doc = self.call(
                "POST",
                f"/api/v1/sessions/{s['id']}/views",
                body,
                s["token"],
                {"Content-Type": f"multipart/form-data; boundary={b}"},
            )
            assert status == 201, doc
        return s


def serve(data: Path, *extra: str) -> tuple[Proc, Client]:
    p = Proc(
        [
            sys.executable,
            "-m",
            "server",
            "serve",
            "--http",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--data",
            str(data),
            "--no-session",
            "--max-queued-jobs",
            "64",
            *extra,
        ]
    )
    port = int(p.wait_for(r"listening on http://127\.0\.0\.1:(\d+)").group(1))
    p.wait_for(r"^Dashboard")
    return p, Client(port)


def run(
    uploads, jobs: int, options: dict, root: Path, workers: int = 0, redis_url: str | None = None, kill: bool = False
) -> dict:
    """One measured run: ``workers`` queue workers (0: the local backend with --workers 2)."""
    data = root / f"data-{workers}-{'kill' if kill else 'plain'}"
    extra = ["--queue", redis_url] if workers else ["--workers", "2"]
    server, client = serve(data, *extra)
    procs = []
    try:
        for i in range(workers):
            assert redis_url is not None  # (workers need the queue)
            w = Proc(
                [
                    sys.executable,
                    "-m",
                    "server",
                    "worker",
                    "--queue",
                    redis_url,
                    "--data",
                    str(data),
                    "--name",
                    f"w{i + 1}",
                    "--concurrency",
                    "1",
                    "--threads",
                    "1",
                    "--lease-s",
                    "6",
                ]
            )
            procs.append(w)
        for w in procs:
            w.wait_for(r"Vantage worker w\d+ ready")
        sessions = [client.session(uploads) for _ in range(jobs)]
        t0 = time.monotonic()
        started = []
        for s in sessions:
            status, doc = client.call("POST", f"/api/v1/sessions/{s['id']}/recommendation", options, s["token"])
            assert status == 202, doc
            started.append((s, doc["job_id"]))
        killed = None
        states: dict[str, dict] = {}
        while True:
            for s, job_id in started:
                if states.get(job_id, {}).get("state") in ("done", "failed", "cancelled"):
                    continue
                states[job_id] = client.call("GET", f"/api/v1/sessions/{s['id']}/jobs/{job_id}", token=s["token"])[1]
            if kill and killed is None:
                running = [j for j in states.values() if j["state"] == "running" and j["fraction"] > 0.1]
                if running:
                    victim = procs[int(running[0]["worker"][1:]) - 1]
                    victim.stop(signal.SIGKILL)
                    killed = victim
            if all(j["state"] in ("done", "failed", "cancelled") for j in states.values()) and len(states) == len(
                started
            ):
                break
            if time.monotonic() - t0 > 1800:
                break
            time.sleep(0.25)
        seconds = time.monotonic() - t0
        done = [j for j in states.values() if j["state"] == "done"]
        if workers:
            duplicates = sum(max(0, sum(w.count(rf"job {job_id}: done") for w in procs) - 1) for _, job_id in started)
        else:
            duplicates = 0
        out = {
            "seconds": round(seconds, 2),
            "jobs_completed": len(done),
            "duplicates": duplicates,
            "lost": len(started) - len(done),
            "errors": sorted({j["error"] for j in states.values() if j["error"]}),
            "by_worker": {
                w: sum(1 for j in done if j["worker"] == w) for w in sorted({j["worker"] for j in done if j["worker"]})
            },
        }
        if kill:
            out["killed_worker"] = killed.cmd[killed.cmd.index("--name") + 1] if killed else None
            out["attempts"] = sorted(j["attempts"] for j in states.values())
        return out
    finally:
        for w in procs:
            w.stop()
        server.stop()
        shutil.rmtree(data, ignore_errors=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=6)
    parser.add_argument("--workers", default="1,2", help="worker counts to measure, comma-separated (default 1,2)")
    parser.add_argument("--views", type=int, default=6, help="synthetic views per job (default 6)")
    parser.add_argument("--size", default="96x72", help="view size (default 96x72)")
    parser.add_argument("--synthesis", action="store_true", help="full jobs (default: no_synthesis, the small job)")
    parser.add_argument("--kill", action="store_true", help="also a run with one worker SIGKILLed mid-job")
    parser.add_argument("--no-local", action="store_true", help="skip the local backend's run")
    args = parser.parse_args(argv)
    counts = [int(x) for x in args.workers.split(",") if x.strip()]
    width, height = (int(x) for x in args.size.lower().split("x"))
    if shutil.which("redis-server") is None:
        print(json.dumps({"error": "redis-server not found (Debian: apt-get install redis-server)"}))
        return 2
    from server.app.simphone import synthetic_uploads

    root = Path(tempfile.mkdtemp(prefix="vantage-scale-out-"))
    uploads = synthetic_uploads(root / "scene", n_views=args.views, width=width, height=height)
    options = {} if args.synthesis else {"no_synthesis": True}
    port = free_port()
    redis = Proc(
        [
            "redis-server",
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--dir",
            str(root),
            "--save",
            "",
            "--appendonly",
            "yes",
        ]
    )
    load_before = os.getloadavg()
    out = {
        "jobs": args.jobs,
        "job": {"views": args.views, "size": args.size, **options},
        "cores": os.cpu_count(),
        "load_average_before": [round(x, 2) for x in load_before],
    }
    try:
        redis.wait_for(r"Ready to accept connections", 20)
        url = f"redis://127.0.0.1:{port}/0"
        runs = {n: run(uploads, args.jobs, options, root, workers=n, redis_url=url) for n in counts}
        local = None if args.no_local else run(uploads, args.jobs, options, root, workers=0)
        killed = (
            run(uploads, args.jobs, options, root, workers=max(counts), redis_url=url, kill=True) if args.kill else None
        )
    finally:
        redis.stop()
        shutil.rmtree(root, ignore_errors=True)
    out["seconds_by_workers"] = {str(n): r["seconds"] for n, r in runs.items()}
    lo, hi = min(counts), max(counts)
    out["speedup"] = round(runs[lo]["seconds"] / runs[hi]["seconds"], 3)
    out["jobs_completed"] = {str(n): r["jobs_completed"] for n, r in runs.items()}
    out["duplicates"] = {str(n): r["duplicates"] for n, r in runs.items()}
    out["lost"] = {str(n): r["lost"] for n, r in runs.items()}
    out["by_worker"] = {str(n): r["by_worker"] for n, r in runs.items()}
    if local is not None:
        out["local_seconds"] = {"workers": 2, "seconds": local["seconds"], "jobs_completed": local["jobs_completed"]}
        out["queue_vs_local"] = round(runs[hi]["seconds"] / local["seconds"], 3) if hi == 2 else None
    if killed is not None:
        out["killed_run"] = killed
    errors = sorted(
        {e for r in [*runs.values(), *([local] if local else []), *([killed] if killed else [])] for e in r["errors"]}
    )
    if errors:
        out["errors"] = errors
    out["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
