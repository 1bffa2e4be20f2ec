"""Server load benchmark: simulated phones stream poses to the live guidance endpoint while a recommendation job
runs; latency percentiles of the guidance replies.

    python -m benchmarks.server_load --phones 10 --hz 30 --seconds 20 [--http] [--no-job] [--aesthetic-model PATH]
                                     [--attackers N]

Starts `vantage serve` on 127.0.0.1 (HTTPS with its own CA unless --http) with a fresh data dir, creates one session
per phone, uploads synthetic basis views to one more session and keeps a recommendation job running on it for the
whole measurement (restarting it when it ends). The phones are asyncio clients on keep-alive connections, each
sending at a fixed rate. With --attackers N, N slowloris connections (request heads trickled a byte a second) and
N uploaders of endless chunked bodies (POST /api/v1/sessions, no token) run from their own loopback addresses
(127.0.0.2 and up) all through the measurement, reconnecting whenever the server cuts them off.
Prints one JSON object: p50_ms, p99_ms, errors, requests (and details); progress to stderr.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import ssl
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def log(msg: str) -> None:
    print(f"[server_load] {msg}", file=sys.stderr, flush=True)


def start_server(data: Path, http: bool, extra: list[str]) -> tuple[subprocess.Popen, str, list[str]]:
    cmd = [
        sys.executable,
        "-m",
        "server",
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        "0",
        "--data",
        str(data),
        "--no-session",
        *(["--http"] if http else []),
        *extra,
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    lines, base = [], None
    assert proc.stdout is not None  # (a pipe)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and base is None:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"listening on (https?://127\.0\.0\.1:\d+)", line)
        base = m.group(1) if m else None
    if base is None:
        proc.kill()
        raise SystemExit("vantage serve did not start:\n" + "".join(lines))

    def drain():
        for line in proc.stdout:
            lines.append(line)

    threading.Thread(target=drain, daemon=True).start()
    return proc, base, lines


class Http:
    """Blocking JSON/multipart calls for the setup (urllib, with the server's CA)."""

    def __init__(self, base: str, ca: Path | None):
        import urllib.request

        self.base = base
        self.ctx = ssl.create_default_context(cafile=str(ca)) if ca else None
        self.urllib = urllib.request

    def call(self, method: str, path: str, body=None, token=None, content_type="application/json"):
        data = json.dumps(body).encode() if body is not None and content_type == "application/json" else body
        req = self.urllib.Request(self.base + path, data=data, method=method)
        if data is not None:
            req.add_header("Content-Type", content_type)
        if token:
            req.add_header("Authorization", f"Bearer {token}")
        try:
            with self.urllib.urlopen(req, context=self.ctx, timeout=60) as res:
                return res.status, json.loads(res.read() or b"null")
        except self.urllib.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"null")

    def upload(self, sid: str, token: str, image: bytes, meta: dict):
        boundary = "vantageboundary7d1f"
        parts = [
            f'--{boundary}\r\nContent-Disposition: form-data; name="meta"\r\n\r\n{json.dumps(meta)}\r\n'.encode(),
            f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="v.jpg"\r\n'
            f"Content-Type: image/jpeg\r\n\r\n".encode()
            + image
            + b"\r\n",
            f"--{boundary}--\r\n".encode(),
        ]
        return self.call(
            "POST", f"/api/v1/sessions/{sid}/views", b"".join(parts), token, f"multipart/form-data; boundary={boundary}"
        )


async def phone(
    index: int,
    host: str,
    port: int,
    ctx,
    sid: str,
    token: str,
    target16: list[float],
    hz: float,
    seconds: float,
    start_at: float,
    latencies: list[float],
    errors: list[str],
    app_ms: list[float],
) -> None:
    """One phone: a keep-alive connection, a pose wandering around a plan cell, a request every 1/hz seconds."""
    rng = np.random.default_rng(index)
    reader, writer = await asyncio.open_connection(host, port, ssl=ctx, server_hostname="127.0.0.1" if ctx else None)
    M = np.asarray(target16, dtype=float).reshape(4, 4).T
    period = 1.0 / hz
    n = int(seconds * hz)
    await asyncio.sleep(max(0.0, start_at - time.perf_counter()) + index * period / 10)
    t_next = time.perf_counter()
    for i in range(n):
        P = M.copy()
        P[:3, 3] += 0.3 * np.sin(0.5 * i / hz + index) * np.array([1.0, 0.2, 0.1]) + rng.normal(0, 0.002, 3)
        body = json.dumps({"world_from_cam": P.T.ravel().tolist(), "mode": "capture"}).encode()
        head = (
            f"POST /api/v1/sessions/{sid}/guidance HTTP/1.1\r\nHost: {host}:{port}\r\n"
            f"Authorization: Bearer {token}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n\r\n"
        ).encode()
        t0 = time.perf_counter()
        try:
            writer.write(head + body)
            await writer.drain()
            status_line = await asyncio.wait_for(reader.readline(), 10)
            length = 0
            while True:
                line = await reader.readline()
                if line in (b"\r\n", b""):
                    break
                if line.lower().startswith(b"content-length:"):
                    length = int(line.split(b":")[1])
                elif line.lower().startswith(b"server-timing:") and b"dur=" in line:
                    app_ms.append(float(line.split(b"dur=")[1].split(b";")[0].split(b",")[0]))
            payload = await reader.readexactly(length)
            latencies.append((time.perf_counter() - t0) * 1000.0)
            status = int(status_line.split()[1])
            if status != 200:
                errors.append(f"phone {index}: HTTP {status} {payload[:120]!r}")
        except (OSError, asyncio.TimeoutError, asyncio.IncompleteReadError, ValueError, IndexError) as exc:
            errors.append(f"phone {index}: {type(exc).__name__}: {exc}")
            reader, writer = await asyncio.open_connection(
                host, port, ssl=ctx, server_hostname="127.0.0.1" if ctx else None
            )
        t_next += period
        delay = t_next - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        else:
            t_next = time.perf_counter()  # running late: do not burst to catch up
    writer.close()


async def slowloris(index: int, host: str, port: int, ctx, until: float, stats: dict) -> None:
    """Half-sent request heads, a byte a second, from 127.0.0.(2 + index); reconnects when cut off."""
    source = (f"127.0.0.{2 + index % 250}", 0)
    while time.perf_counter() < until:
        try:
            reader, writer = await asyncio.open_connection(
                host, port, ssl=ctx, local_addr=source, server_hostname="127.0.0.1" if ctx else None
            )
            stats["slowloris_connections"] += 1
            writer.write(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n")
            while time.perf_counter() < until:
                writer.write(b"X")
                await writer.drain()
                try:
                    data = await asyncio.wait_for(reader.read(100), 1.0)
                except asyncio.TimeoutError:
                    continue
                if data or reader.at_eof():
                    stats["slowloris_cut"] += 1
                    break
            writer.close()
        except (OSError, ssl.SSLError, asyncio.TimeoutError):
            await asyncio.sleep(0.2)


async def uploader(index: int, host: str, port: int, ctx, until: float, stats: dict) -> None:
    """An endless chunked body to POST /api/v1/sessions from 127.0.0.(2 + index); reconnects when refused."""
    source = (f"127.0.0.{2 + index % 250}", 0)
    chunk = b"%x\r\n" % 65536 + b"0" * 65536 + b"\r\n"
    while time.perf_counter() < until:
        try:
            reader, writer = await asyncio.open_connection(
                host, port, ssl=ctx, local_addr=source, server_hostname="127.0.0.1" if ctx else None
            )
            writer.write(
                b"POST /api/v1/sessions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Transfer-Encoding: chunked\r\n\r\n"
            )
            answer = asyncio.ensure_future(reader.readline())
            while time.perf_counter() < until and not answer.done() and not writer.transport.is_closing():
                writer.write(chunk)
                await writer.drain()
                await asyncio.sleep(0)  # a refused upload must not spin: let the answer in
                stats["upload_bytes"] += len(chunk)
            try:
                status = await asyncio.wait_for(answer, 5)
                stats["upload_refusals"][status.split(b" ")[1].decode() if status.count(b" ") else "closed"] += 1
            finally:
                answer.cancel()
            writer.close()
        except (OSError, ssl.SSLError, asyncio.TimeoutError, IndexError):
            stats["upload_refusals"]["reset"] += 1
            await asyncio.sleep(0.05)


def attack_main(args) -> int:
    """The attackers' process: runs for --seconds against --attack-target, prints its counts as one JSON line."""
    from collections import Counter

    host, port = args.attack_target.rsplit(":", 1)
    ctx = ssl.create_default_context(cafile=args.attack_ca) if args.attack_ca else None
    stats: dict = {"slowloris_connections": 0, "slowloris_cut": 0, "upload_bytes": 0, "upload_refusals": Counter()}

    async def run():
        until = time.perf_counter() + args.seconds
        kinds = [{"slowloris": slowloris, "upload": uploader}[k] for k in args.attack_kinds.split(",")]
        await asyncio.gather(
            *[f(i, host, int(port), ctx, until, stats) for i in range(args.attack_only) for f in kinds],
            return_exceptions=True,
        )

    asyncio.run(run())
    stats["upload_refusals"] = dict(stats["upload_refusals"])
    print(json.dumps(stats), flush=True)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--phones", type=int, default=10)
    p.add_argument("--hz", type=float, default=30.0)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--http", action="store_true", help="plain HTTP instead of HTTPS")
    p.add_argument("--threads", type=int, default=None, help="the server's request threads (default: serve's)")
    p.add_argument("--no-job", action="store_true", help="no recommendation job during the measurement")
    p.add_argument(
        "--baseline-seconds",
        type=float,
        default=0.0,
        help="first measure this long without a job, for comparison (reported as baseline_no_job)",
    )
    p.add_argument("--job-views", type=int, default=12, help="basis views of the job's synthetic session")
    p.add_argument("--aesthetic-model", default=None, help="plug-in ONNX scorer for the job (default: bundled)")
    p.add_argument(
        "--attackers",
        type=int,
        default=0,
        help="N slowloris connections and N chunked-body uploaders while the phones stream",
    )
    p.add_argument(
        "--external",
        default=None,
        metavar="URL",
        help="measure a server already running the app at URL (e.g. gunicorn) instead of starting one",
    )
    p.add_argument("--external-ca", default=None, help="CA certificate for --external over HTTPS")
    p.add_argument("--attack-only", type=int, default=0, help=argparse.SUPPRESS)  # the attackers' own process
    p.add_argument("--attack-target", default=None, help=argparse.SUPPRESS)
    p.add_argument("--attack-ca", default=None, help=argparse.SUPPRESS)
    p.add_argument("--attack-kinds", default="slowloris,upload", help="which attackers (default both)")
    args = p.parse_args(argv)
    if args.attack_only:
        return attack_main(args)

    from server.app.simphone import synthetic_uploads

    with tempfile.TemporaryDirectory(prefix="vantage-load-") as tmp_name:
        tmp = Path(tmp_name)
        extra = ["--threads", str(args.threads)] if args.threads else []
        if args.aesthetic_model:
            extra += ["--aesthetic-model", str(Path(args.aesthetic_model).resolve())]
        proc: subprocess.Popen | None
        lines: list[str]
        if args.external:  # another server running the same app (docs/server.md, "Which server")
            proc, base, lines = None, args.external.rstrip("/"), []
        else:
            proc, base, lines = start_server(tmp / "data", args.http, extra)
        try:
            ca = (
                (Path(args.external_ca) if args.external_ca else None)
                if args.external
                else (None if args.http else tmp / "data" / "tls" / "ca.crt")
            )
            http = Http(base, ca)
            host, port = "127.0.0.1", int(base.rsplit(":", 1)[1])
            phones = []
            for _ in range(args.phones):
                status, s = http.call("POST", "/api/v1/sessions", {})
                assert status == 201, s
                phones.append((s["id"], s["token"], s["plan"]["cells"][0]["ar_world_from_cam"]))
            ctx = ssl.create_default_context(cafile=str(ca)) if ca else None

            def measure(seconds: float) -> dict:
                latencies: list[float] = []
                errors: list[str] = []
                app_ms: list[float] = []

                attack: dict = {}

                async def run_all():
                    start_at = time.perf_counter() + 0.5
                    await asyncio.gather(
                        *[
                            phone(
                                i,
                                host,
                                port,
                                ctx,
                                sid,
                                tok,
                                cell,
                                args.hz,
                                seconds,
                                start_at,
                                latencies,
                                errors,
                                app_ms,
                            )
                            for i, (sid, tok, cell) in enumerate(phones)
                        ]
                    )

                attackers = None
                if args.attackers:  # other machines in truth: a process of their own, not the phones' event loop
                    attackers = subprocess.Popen(
                        [
                            sys.executable,
                            "-m",
                            "benchmarks.server_load",
                            "--attack-only",
                            str(args.attackers),
                            "--attack-target",
                            f"{host}:{port}",
                            "--seconds",
                            str(seconds + 2),
                            "--attack-kinds",
                            args.attack_kinds,
                            *(["--attack-ca", str(ca)] if ca else []),
                        ],
                        cwd=REPO,
                        stdout=subprocess.PIPE,
                        text=True,
                    )
                    time.sleep(1.0)  # the attack is under way before the phones start

                load_before = os.getloadavg()[0]
                t0 = time.perf_counter()
                asyncio.run(run_all())
                wall = time.perf_counter() - t0
                if attackers is not None:
                    out, _ = attackers.communicate(timeout=60)
                    attack.update(json.loads(out.strip().splitlines()[-1]))
                for e in errors[:5]:
                    log(e)
                lat = np.asarray(latencies) if latencies else np.asarray([float("nan")])
                pct = lambda a, q: round(float(np.percentile(a, q)), 2) if len(a) else None  # noqa: E731
                return {
                    "p50_ms": pct(lat, 50),
                    "p99_ms": pct(lat, 99),
                    "errors": len(errors),
                    "requests": len(latencies) + sum(1 for e in errors if "HTTP" not in e),
                    "max_ms": round(float(lat.max()), 2),
                    "app_p50_ms": pct(app_ms, 50),
                    "app_p99_ms": pct(app_ms, 99),
                    "achieved_rps": round(len(latencies) / wall, 1),
                    "loadavg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],  # others' load
                    **({"attackers": {"n": args.attackers, **attack}} if args.attackers else {}),
                }

            baseline = None
            if args.baseline_seconds > 0:
                log(f"baseline without a job: {args.phones} phones x {args.hz:g} Hz for {args.baseline_seconds:g} s")
                baseline = measure(args.baseline_seconds)
            job: dict = {"enabled": not args.no_job, "runs": 0, "states": [], "stages": set()}
            stop = threading.Event()
            if not args.no_job:
                log(f"rendering {args.job_views} synthetic views for the job's session")
                uploads = synthetic_uploads(tmp / "synthetic", n_views=args.job_views, width=240, height=180)
                status, js = http.call("POST", "/api/v1/sessions", {})
                for image, meta in uploads:
                    assert http.upload(js["id"], js["token"], image, meta)[0] == 201

                def keep_job_running():
                    while not stop.is_set():
                        status, r = http.call("POST", f"/api/v1/sessions/{js['id']}/recommendation", {}, js["token"])
                        if status != 202:
                            job["states"].append(f"start: HTTP {status}")
                            return
                        job["runs"] += 1
                        while not stop.is_set():
                            _, j = http.call(
                                "GET", f"/api/v1/sessions/{js['id']}/jobs/{r['job_id']}", None, js["token"]
                            )
                            job["stages"].add(j["stage"])
                            if j["state"] not in ("queued", "running"):
                                job["states"].append(j["state"] if j["state"] != "failed" else f"failed: {j['error']}")
                                break
                            time.sleep(0.5)
                        if job["states"] and job["states"][-1].startswith("failed"):
                            return  # a failing pipeline would make no load: report it instead of looping

                threading.Thread(target=keep_job_running, daemon=True).start()
                time.sleep(8)  # let the job get past its start-up into the pipeline's heavy stages
            log(
                f"{args.phones} phones x {args.hz:g} Hz for {args.seconds:g} s against {base}"
                + (" while a recommendation job runs" if not args.no_job else "")
            )
            out = measure(args.seconds)
            stop.set()
            out.update(
                {
                    "phones": args.phones,
                    "hz": args.hz,
                    "seconds": args.seconds,
                    "scheme": base.split(":", 1)[0],
                    "server": args.external and "external" or "vantage serve",
                    "cpus": os.cpu_count(),
                    "job": {
                        "enabled": job["enabled"],
                        "runs": job["runs"],
                        "ended": job["states"],
                        "stages_seen": sorted(job["stages"] - {""}),
                    },
                }
            )
            if baseline is not None:
                out["baseline_no_job"] = baseline
            print(json.dumps(out))
            return 0
        finally:
            if proc is not None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()


if __name__ == "__main__":
    sys.exit(main())
