"""Issue 18: the server against hostile or careless clients, each check against a real `vantage serve` on loopback
(HTTPS and --http). Attackers bind their own loopback addresses (127.0.0.2 and up) so per-client limits can tell
them from the phone at 127.0.0.1. Every wait is bounded."""

from __future__ import annotations

import http.client
import io
import json
import os
import re
import shlex
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from server.app.simphone import jpeg_bytes, noise_image, synthetic_uploads

REPO = Path(__file__).resolve().parents[1]


class Serve:
    """`vantage serve` on 127.0.0.1 (port 0) in a child process; ``prefix`` wraps the command (e.g. unshare)."""

    def __init__(
        self, data: Path, *extra: str, http_only: bool = True, env: dict | None = None, prefix: list[str] | None = None
    ):
        self.data, self.https = Path(data), not http_only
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
            *(["--http"] if http_only else []),
            *extra,
        ]
        if prefix:  # the last item of prefix is the start of a shell script that ends by running the server
            cmd = [*prefix[:-1], prefix[-1] + " " + " ".join(shlex.quote(str(c)) for c in cmd)]
        self.proc = subprocess.Popen(
            cmd,
            cwd=REPO,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self.port = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line)
            m = re.search(r"listening on https?://127\.0\.0\.1:(\d+)", line)
            if m:
                self.port = int(m.group(1))
            if self.port and (line.startswith("Dashboard") if http_only else "ca.crt" in line):
                break  # the last line serve prints at start
        if self.port is None:
            self.stop()
            raise AssertionError("vantage serve did not start:\n" + "".join(self.lines))
        threading.Thread(target=lambda: [self.lines.append(x) for x in self.proc.stdout], daemon=True).start()
        self.ctx = ssl.create_default_context(cafile=str(self.data / "tls" / "ca.crt")) if self.https else None

    def conn(self, source: str = "127.0.0.1", timeout: float = 30) -> http.client.HTTPConnection:
        if self.https:
            return http.client.HTTPSConnection(
                "127.0.0.1", self.port, context=self.ctx, timeout=timeout, source_address=(source, 0)
            )
        return http.client.HTTPConnection("127.0.0.1", self.port, timeout=timeout, source_address=(source, 0))

    def call(
        self,
        method: str,
        path: str,
        body=None,
        token: str | None = None,
        source: str = "127.0.0.1",
        headers: dict | None = None,
        raw: bool = False,
    ):
        """(status, headers, JSON body or bytes)."""
        c = self.conn(source)
        h = dict(headers or {})
        if body is not None and not isinstance(body, bytes):
            body = json.dumps(body).encode()
            h.setdefault("Content-Type", "application/json")
        if token:
            h["Authorization"] = f"Bearer {token}"
        try:
            c.request(method, path, body=body, headers=h)
            r = c.getresponse()
            data = r.read()
            return r.status, dict(r.getheaders()), (data if raw else json.loads(data or b"null"))
        finally:
            c.close()

    def session(self, source: str = "127.0.0.1") -> dict:
        status, _, doc = self.call("POST", "/api/v1/sessions", {}, source=source)
        assert status == 201, doc
        return doc

    def upload(self, s: dict, image: bytes, meta: dict, route: str = "views"):
        boundary = uuid.uuid4().hex
        body = (
            (
                f'--{boundary}\r\nContent-Disposition: form-data; name="meta"\r\n\r\n{json.dumps(meta)}\r\n'
                f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="v.jpg"\r\n'
                f"Content-Type: image/jpeg\r\n\r\n"
            ).encode()
            + image
            + f"\r\n--{boundary}--\r\n".encode()
        )
        return self.call(
            "POST",
            f"/api/v1/sessions/{s['id']}/{route}",
            body,
            s["token"],
            headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
        )

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture(params=["http", "https"])
def scheme(request):
    return request.param


@pytest.fixture
def served(tmp_path, scheme):
    s = Serve(tmp_path / "data", http_only=scheme == "http")
    yield s
    s.stop()


def unposed_meta(width=64, height=48) -> dict:
    return {"width": width, "height": height}


def wait_for(predicate, timeout: float, step: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"not within {timeout} s")


# ---------------------------------------------------------------- 1. the job system survives its own errors


def _job(served: Serve, s: dict, job_id: str) -> dict:
    return served.call("GET", f"/api/v1/sessions/{s['id']}/jobs/{job_id}", token=s["token"])[2]


def test_database_locked_past_busy_timeout_does_not_stop_the_pool(tmp_path):
    """Another process holds the database locked for 4 s against a 0.5 s busy timeout while a job runs: the job
    still ends, the pool runs the next job, and nothing a client receives names a server path."""
    served = Serve(tmp_path / "data", env={"VANTAGE_DB_BUSY_TIMEOUT_S": "0.5"})
    try:
        uploads = synthetic_uploads(tmp_path / "synthetic", n_views=6, width=96, height=72)
        sessions = []
        for _ in range(2):
            s = served.session()
            for image, meta in uploads:
                assert served.upload(s, image, meta)[0] == 201
            sessions.append(s)
        a, b = sessions
        status, _, started = served.call(
            "POST", f"/api/v1/sessions/{a['id']}/recommendation", {"no_synthesis": True}, a["token"]
        )
        assert status == 202, started
        locker = subprocess.Popen(
            [
                sys.executable,
                "-c",
                (
                    "import sqlite3, sys, time\n"
                    "c = sqlite3.connect(sys.argv[1], timeout=30, isolation_level=None)\n"
                    "c.execute('BEGIN EXCLUSIVE'); print('locked', flush=True); time.sleep(4); c.execute('COMMIT')\n"
                ),
                str(tmp_path / "data" / "vantage.sqlite3"),
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert locker.stdout.readline().strip() == "locked"
        locker.wait(30)
        first = wait_for(
            lambda: (j := _job(served, a, started["job_id"]))["state"] not in ("queued", "running") and j, 180
        )
        assert first["state"] in ("done", "failed"), first
        status, _, second = served.call(
            "POST", f"/api/v1/sessions/{b['id']}/recommendation", {"no_synthesis": True}, b["token"]
        )
        assert status == 202, second
        done = wait_for(
            lambda: (j := _job(served, b, second["job_id"]))["state"] not in ("queued", "running") and j, 180
        )
        assert done["state"] == "done", done
        _, _, result = served.call("GET", f"/api/v1/sessions/{b['id']}/recommendation", token=b["token"], raw=True)
        _, _, report = served.call(
            "GET", f"/api/v1/sessions/{b['id']}/recommendation/report.html", token=b["token"], raw=True
        )
        for text in (result, report):
            assert str(tmp_path).encode() not in text and b"/sessions/" not in text
        log = "".join(served.lines)
        assert "retrying in" in log or "progress not written" in log, log[-2000:]  # the lock did meet the job
    finally:
        served.stop()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the runner killed on purpose
def test_supervisor_fails_orphans_replaces_dead_runners_and_cancel_always_ends(tmp_path):
    """The real pool and database in-process: a job left `running` with no runner is failed with a reason; a cancel
    of such a job ends it; a runner thread that dies is replaced and the next job runs."""
    from server.app import create_app
    from server.app.jobs import ORPHAN_REASON
    from server.app.simphone import multipart

    app = create_app(
        {"DATA_DIR": tmp_path / "data", "WATCHDOG_S": 0.2, "RECOMMEND_FUNCTION": "vantage_no_pipeline:run"}
    )  # jobs fail at once: no pipeline here
    client = app.test_client()
    s = client.post("/api/v1/sessions", json={}).get_json()
    auth = {"Authorization": f"Bearer {s['token']}"}
    assert (
        client.post(
            f"/api/v1/sessions/{s['id']}/views", headers=auth, data=multipart(jpeg_bytes(noise_image()), unposed_meta())
        ).status_code
        == 201
    )
    v = app.extensions["vantage"]

    def fake_job(cancel_requested=0):
        job_id = uuid.uuid4().hex
        with v.db.transaction() as conn:
            conn.execute(
                "INSERT INTO jobs (id, session_id, kind, state, created, started, cancel_requested)"
                " VALUES (?, ?, 'recommendation', 'running', ?, ?, ?)",
                (job_id, s["id"], time.time(), time.time(), cancel_requested),
            )
        return job_id

    def state(job_id):
        return client.get(f"/api/v1/sessions/{s['id']}/jobs/{job_id}", headers=auth).get_json()

    orphan = fake_job()  # as the reproduced failure left it: running, its runner thread gone
    job = wait_for(lambda: (j := state(orphan))["state"] != "running" and j, 5)
    assert job["state"] == "failed" and job["error"] == ORPHAN_REASON
    # a job started while an orphan sits in the session can be cancelled, and the cancel takes effect
    other = fake_job()
    r = client.post(f"/api/v1/sessions/{s['id']}/jobs/{other}/cancel", headers=auth)
    assert r.status_code in (202, 409)
    assert wait_for(lambda: state(other)["state"] in ("cancelled", "failed"), 5)

    # a runner thread that dies (here: SystemExit escapes its guard) is replaced
    pool = v.jobs
    original = pool._run
    calls = []

    def dying_run(job_id):
        if not calls:
            calls.append(job_id)
            raise SystemExit("runner killed")
        return original(job_id)

    pool._run = dying_run
    try:
        first = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()["job_id"]
        job = wait_for(lambda: (j := state(first))["state"] not in ("queued", "running") and j, 10)
        assert job["state"] == "failed"
        second = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()["job_id"]
        assert wait_for(lambda: state(second)["state"] not in ("queued", "running"), 30)
        assert len([t for t in pool._threads if t.is_alive()]) == pool.workers
    finally:
        pool._run = original


def test_job_errors_name_the_view_not_a_server_path():
    from server.app.jobs import client_message

    message = (
        "/srv/vantage/sessions/ab/jobs/cd/input/scene.json: image 'images/view0004.jpg' is 120x160 but the "
        "scene says 160x120; see /srv/vantage/sessions/ab/jobs/cd/result/log.txt"
    )
    out = client_message(message, {"view0004": "f" * 32}, "/srv/vantage")
    assert f"view {'f' * 32}" in out and "/srv" not in out and "images/" not in out
    assert "is 120x160 but the scene says 160x120" in out


def test_queued_job_bound_503_and_cancel_of_queued_jobs(tmp_path):
    served = Serve(tmp_path / "data", "--max-queued-jobs", "2")
    try:
        uploads = synthetic_uploads(tmp_path / "synthetic", n_views=6, width=96, height=72)
        jobs = []
        for _ in range(4):
            s = served.session()
            for image, meta in uploads:
                assert served.upload(s, image, meta)[0] == 201
            status, headers, doc = served.call("POST", f"/api/v1/sessions/{s['id']}/recommendation", {}, s["token"])
            jobs.append((s, status, headers, doc))
        statuses = [j[1] for j in jobs]
        assert statuses[:3] == [202, 202, 202] and statuses[3] == 503, statuses  # 1 running + 2 queued, then full
        s, _, headers, doc = jobs[3]
        assert doc["error"]["code"] == "queue_full" and int(headers["Retry-After"]) > 0
        for s, _, _, doc in jobs[:3]:
            r = served.call("POST", f"/api/v1/sessions/{s['id']}/jobs/{doc['job_id']}/cancel", {}, s["token"])
            assert r[0] in (202, 409)
        for s, _, _, doc in jobs[:3]:
            assert wait_for(
                lambda s=s, doc=doc: _job(served, s, doc["job_id"])["state"] in ("cancelled", "done", "failed"), 60
            )
    finally:
        served.stop()


# ---------------------------------------------------------------- 2. bounded resources for strangers


def _spooled_files(pid: int) -> dict[str, int]:
    """The regular files the server process holds open (waitress spools bodies to temp files): path -> bytes."""
    files = {}
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            st = os.stat(f"/proc/{pid}/fd/{fd}")
            path = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if (st.st_mode & 0o170000) == 0o100000 and not path.endswith(("sqlite3", "sqlite3-wal", "sqlite3-shm")):
            files[f"{fd}:{path}"] = st.st_size
    return files


def _spooled_bytes(pid: int) -> int:
    return sum(_spooled_files(pid).values())


def _chunked_flood(served: Serve, path: str, token: str | None, total: int, peak: list[int]) -> tuple[int, int]:
    """Send ``total`` bytes as a chunked body; (status the server answered, bytes it took before answering)."""
    sock = socket.create_connection(("127.0.0.1", served.port), timeout=30, source_address=("127.0.0.2", 0))
    if served.ctx:
        sock = served.ctx.wrap_socket(sock, server_hostname="127.0.0.1")
    head = (
        f"POST {path} HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n"
        f"Content-Type: {'application/json' if token is None else 'multipart/form-data; boundary=b'}\r\n"
        + (f"Authorization: Bearer {token}\r\n" if token else "")
        + "\r\n"
    ).encode()
    sock.sendall(head)
    chunk = b"%x\r\n" % 65536 + b"0" * 65536 + b"\r\n"
    sent = 0
    try:
        while sent < total:
            sock.sendall(chunk)
            sent += 65536
            if sent % (4 << 20) == 0:
                files = _spooled_files(served.proc.pid)
                peak.append(sum(files.values()))
                spool = str((served.data / "spool").resolve())
                elsewhere = [f for f, n in files.items() if n and spool not in f and "/tls/" not in f]
                assert not elsewhere, f"bodies spooled outside {spool}: {elsewhere}"
    except (BrokenPipeError, ConnectionResetError, ssl.SSLError, OSError):
        pass
    sock.settimeout(10)
    data = b""
    try:
        while b"\r\n\r\n" not in data:
            more = sock.recv(65536)
            if not more:
                break
            data += more
    except (OSError, ssl.SSLError):
        pass
    sock.close()
    m = re.match(rb"HTTP/1\.1 (\d+)", data)
    return (int(m.group(1)) if m else 0), sent


def test_chunked_100mb_bodies_refused_early(served):
    """A 100 MB chunked upload is a 413 once past the image limit, with less than 30 MB spooled by waitress."""
    peak: list[int] = []
    # a JSON route takes a small body with a Content-Length: a chunked one is refused at its head
    status, sent = _chunked_flood(served, "/api/v1/sessions", None, 100 << 20, peak)
    assert status == 411 and sent < 30 << 20, (status, sent)
    s = served.session()
    status, sent = _chunked_flood(served, f"/api/v1/sessions/{s['id']}/views", s["token"], 100 << 20, peak)
    assert status == 413 and sent < 40 << 20, (status, sent)  # what sat in socket buffers counts here too
    assert max(peak + [0]) < 30 << 20, peak
    r = served.call("POST", "/api/v1/sessions", {}, headers={"Content-Length": str(100 << 20)}, raw=True)
    assert r[0] == 413  # refused on its Content-Length, before a byte of the body is read
    assert served.call("GET", "/api/v1/health")[0] == 200


def _refused_once(served: Serve, source: str) -> int:
    """One chunked POST /sessions (refused 411 at its head) from ``source``: the status, 0 if closed unanswered."""
    try:
        sock = socket.create_connection(("127.0.0.1", served.port), timeout=10, source_address=(source, 0))
        if served.ctx:
            sock = served.ctx.wrap_socket(sock, server_hostname="127.0.0.1")
        sock.sendall(b"POST /api/v1/sessions HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n")
        data = sock.recv(200)
        sock.close()
    except (OSError, ssl.SSLError):
        return 0
    m = re.match(rb"HTTP/1\.1 (\d+)", data)
    return int(m.group(1)) if m else 0


def test_an_address_refused_again_and_again_loses_its_handshakes(served):
    """Each refused request spends 8 of its address's 64 new connections: a client that keeps sending what is
    refused is soon closed before any TLS work (that CPU is the phones' tail), and nobody else is affected."""
    answers = [_refused_once(served, "127.0.0.8") for _ in range(24)]
    assert answers[0] == 411, answers
    assert answers.count(411) <= 16 and answers[-1] == 0, answers  # without the penalty all 24 are answered
    assert _refused_once(served, "127.0.0.9") == 411  # another address still gets its answer
    assert served.call("GET", "/api/v1/health")[0] == 200


def test_idle_and_slow_connections_do_not_lock_out_the_phone(tmp_path, scheme):
    served = Serve(tmp_path / "data", "--header-timeout", "3", http_only=scheme == "http")
    held = []
    try:
        refused = 0
        for _ in range(250):  # a slowloris from 127.0.0.2: half-sent request heads
            sock = socket.create_connection(("127.0.0.1", served.port), timeout=10, source_address=("127.0.0.2", 0))
            try:
                if served.ctx:
                    sock = served.ctx.wrap_socket(sock, server_hostname="127.0.0.1")
                sock.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\nX-a: ")
            except (OSError, ssl.SSLError):
                refused += 1
            held.append(sock)
        t0 = time.monotonic()
        status, _, doc = served.call("GET", "/api/v1/health")
        assert status == 200 and doc["ok"] and time.monotonic() - t0 < 2.0
        # beyond 32 from one address the newcomers were answered 503 and closed
        answers = []
        for sock in held[40:60]:
            sock.settimeout(5)
            try:
                answers.append(sock.recv(200))
            except (OSError, ssl.SSLError):
                answers.append(b"")
        assert sum(a.startswith(b"HTTP/1.1 503") for a in answers) >= 15, answers[:3]
        # the ones let in are cut once their head takes longer than --header-timeout
        first = held[0]
        first.settimeout(8)
        t0 = time.monotonic()
        data = first.recv(200)
        assert data.startswith(b"HTTP/1.1 408") and time.monotonic() - t0 < 6, data
    finally:
        for sock in held:
            sock.close()
        served.stop()


def test_session_rate_limit_per_client_and_no_cross_site_posts(served):
    for content_type, body in (
        ("text/plain", b"{}"),
        ("application/x-www-form-urlencoded", b"a=1"),
        ("multipart/form-data; boundary=x", b"--x--\r\n"),
    ):
        status, _, doc = served.call(
            "POST", "/api/v1/sessions", body, headers={"Content-Type": content_type}, source="127.0.0.3"
        )
        assert status == 415 and doc["error"]["code"] == "unsupported_media_type"
    statuses = [
        served.call("POST", "/api/v1/sessions", {}, source="127.0.0.4", headers={"X-Forwarded-For": f"10.0.0.{i}"})[0]
        for i in range(31)
    ]
    assert statuses[:30] == [201] * 30 and statuses[30] == 429, statuses
    status, headers, doc = served.call("POST", "/api/v1/sessions", {}, source="127.0.0.4")
    assert status == 429 and int(headers["Retry-After"]) >= 1 and doc["error"]["code"] == "rate_limited"
    assert served.call("POST", "/api/v1/sessions", {}, source="127.0.0.5")[0] == 201  # another client is not held up


def test_quota_reached_507_and_nothing_stored_is_lost(tmp_path):
    served = Serve(tmp_path / "data", "--quota-gb", "0.0004")  # 400 kB for everything
    try:
        s = served.session()
        stored, status, doc = [], 201, None
        for i in range(40):
            image = jpeg_bytes(noise_image(160, 120, seed=i), 95)  # ~ 30 kB each
            status, _, doc = served.upload(s, image, unposed_meta(160, 120))
            if status != 201:
                break
            stored.append((doc["id"], image))
        assert status == 507 and doc["error"]["code"] == "insufficient_storage", (status, doc)
        assert 3 <= len(stored) < 40
        for view_id, image in stored:
            st, _, data = served.call(
                "GET", f"/api/v1/sessions/{s['id']}/views/{view_id}/image", token=s["token"], raw=True
            )
            assert st == 200 and data == image
        assert (
            served.call(
                "POST",
                f"/api/v1/sessions/{s['id']}/guidance",
                {"world_from_cam": np.eye(4).ravel().tolist()},
                s["token"],
            )[0]
            == 200
        )
    finally:
        served.stop()


def test_sessions_expire_after_ttl_and_their_files_go(tmp_path):
    served = Serve(tmp_path / "data", "--session-ttl", "3")
    try:
        idle, used = served.session(), served.session()
        assert served.upload(idle, jpeg_bytes(noise_image()), unposed_meta())[0] == 201
        folder = tmp_path / "data" / "sessions" / idle["id"]
        assert folder.is_dir()
        deadline = time.monotonic() + 6
        while time.monotonic() < deadline:  # one session is used all along, the other not at all
            assert served.call("GET", f"/api/v1/sessions/{used['id']}", token=used["token"])[0] == 200
            time.sleep(0.5)
        assert wait_for(lambda: served.call("GET", f"/api/v1/sessions/{idle['id']}", token=idle["token"])[0] == 404, 6)
        assert not folder.exists()
        assert served.call("GET", f"/api/v1/sessions/{used['id']}", token=used["token"])[0] == 200
    finally:
        served.stop()


# ---------------------------------------------------------------- 3. validation at the door


def _exif_jpeg(width: int, height: int, orientation: int) -> bytes:
    from PIL import Image

    exif = Image.Exif()
    exif[0x0112] = orientation
    out = io.BytesIO()
    Image.fromarray(noise_image(width, height)).save(out, "JPEG", exif=exif.tobytes())
    return out.getvalue()


def test_exif_rotated_jpeg_stored_as_the_pipeline_reads_it(served, tmp_path):
    from server.pipeline.scene import load_rgb

    s = served.session()
    rotated = _exif_jpeg(160, 120, 6)
    status, _, doc = served.upload(s, rotated, unposed_meta(160, 120))
    assert status == 201, doc
    path = tmp_path / "seen.jpg"
    path.write_bytes(rotated)
    h, w = load_rgb(path).shape[:2]  # what the pipeline's decoder makes of it
    assert (doc["view"]["width"], doc["view"]["height"]) == (w, h) == (120, 160)
    st, _, thumb = served.call(
        "GET", f"/api/v1/sessions/{s['id']}/views/{doc['id']}/thumb.jpg", token=s["token"], raw=True
    )
    from PIL import Image

    assert st == 200 and Image.open(io.BytesIO(thumb)).size[0] < Image.open(io.BytesIO(thumb)).size[1]
    # a posed view's projection describes the pixels as sent: a rotated one is refused, naming the field
    cell = s["plan"]["cells"][0]["ar_world_from_cam"]
    meta = {"world_from_cam": cell, "width": 160, "height": 120, "K": [[150, 0, 80], [0, 150, 60], [0, 0, 1]]}
    status, _, doc = served.upload(s, rotated, meta)
    assert status == 400 and doc["error"]["message"].startswith("image:") and "orientation" in doc["error"]["message"]


@pytest.mark.parametrize(
    "field,value,mentions",
    [
        ("projection", lambda p: [1e308, *p[1:]], "fx"),
        ("projection", lambda p: [*p[:8], 5.0, *p[9:]], "principal point"),
        ("projection", lambda p: [*p[:5], 1e-12, *p[6:]], "fy"),
    ],
)
def test_bad_intrinsics_400_naming_the_field(served, field, value, mentions):
    from guidance.frames import projection_from_K

    s = served.session()
    K = np.array([[150.0, 0, 80], [0, 150, 60], [0, 0, 1]])
    meta = {
        "world_from_cam": s["plan"]["cells"][0]["ar_world_from_cam"],
        "width": 160,
        "height": 120,
        "projection": value(list(projection_from_K(K, 160, 120))),
    }
    status, _, doc = served.upload(s, jpeg_bytes(noise_image(160, 120)), meta)
    assert status == 400 and doc["error"]["message"].startswith(f"{field}:") and mentions in doc["error"]["message"]
    bad_k = {**meta, "K": [[150, 0, 500], [0, 150, 60], [0, 0, 1]]}
    del bad_k["projection"]
    status, _, doc = served.upload(s, jpeg_bytes(noise_image(160, 120)), bad_k)
    assert status == 400 and doc["error"]["message"].startswith("K:")
    assert served.call("GET", f"/api/v1/sessions/{s['id']}", token=s["token"])[2]["view_count"] == 0


# ---------------------------------------------------------------- 4. clear errors


def test_deeply_nested_json_is_400_on_every_json_route(served):
    s = served.session()
    deep = ("[" * 5000 + "]" * 5000).encode()
    routes = [
        "/api/v1/sessions",
        f"/api/v1/sessions/{s['id']}/plan",
        f"/api/v1/sessions/{s['id']}/guidance",
        f"/api/v1/sessions/{s['id']}/recommendation",
    ]
    for route in routes:
        status, _, doc = served.call("POST", route, deep, s["token"], headers={"Content-Type": "application/json"})
        assert status == 400 and doc["error"]["code"] == "invalid_json", (route, status, doc)


def test_delete_during_uploads_is_404_and_leaves_no_folder(served):
    image = jpeg_bytes(noise_image(2400, 1800), 95)  # large enough that decoding overlaps the delete
    outcomes = []
    for delay in (0.0, 0.05, 0.1, 0.2, 0.3):
        s = served.session()
        results = []
        threads = [
            threading.Thread(
                target=lambda s=s, results=results: results.append(served.upload(s, image, unposed_meta(2400, 1800)))
            )
            for _ in range(3)
        ]
        for t in threads:
            t.start()
        time.sleep(delay)
        assert served.call("DELETE", f"/api/v1/sessions/{s['id']}", token=s["token"])[0] == 200
        for t in threads:
            t.join(60)
        outcomes += [r[0] for r in results]
        time.sleep(0.2)
        assert not (served.data / "sessions" / s["id"]).exists()
    assert set(outcomes) <= {201, 404}, (outcomes, "".join(served.lines)[-3000:])


def test_orphan_files_removed_at_start(tmp_path):
    data = tmp_path / "data"
    served = Serve(data)
    try:
        s = served.session()
        status, _, doc = served.upload(s, jpeg_bytes(noise_image()), unposed_meta())
        assert status == 201
    finally:
        served.stop()
    folder = data / "sessions" / s["id"]
    strays = [
        folder / "views" / f"{uuid.uuid4().hex}.jpg",
        folder / "thumbs" / f"{uuid.uuid4().hex}.jpg",
        folder / "views" / f".{doc['id']}.jpg.abc.tmp",
        folder / f"final-{uuid.uuid4().hex}.jpg",
        data / "sessions" / uuid.uuid4().hex / "views" / "x.jpg",
    ]
    for path in strays:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"left by a kill -9")
    served = Serve(data)
    try:
        assert not any(p.exists() for p in strays)
        assert not strays[-1].parent.parent.exists()
        st, _, _ = served.call("GET", f"/api/v1/sessions/{s['id']}/views/{doc['id']}/image", token=s["token"], raw=True)
        assert st == 200
    finally:
        served.stop()


def _unshare_ok() -> bool:
    if not shutil.which("unshare"):
        return False
    return (
        subprocess.run(
            ["unshare", "-r", "-m", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"], capture_output=True
        ).returncode
        == 0
    )


@pytest.mark.skipif(not _unshare_ok(), reason="needs unshare -r -m to mount a small tmpfs")
def test_disk_full_is_507_and_guidance_still_answers(tmp_path):
    """The data folder on a 4 MB tmpfs (a private mount namespace): uploads until the disk is really full."""
    mount = tmp_path / "small"
    mount.mkdir()
    served = Serve(
        mount / "data",
        "--min-free-percent",
        "0",
        prefix=["unshare", "-r", "-m", "sh", "-c", f"mount -t tmpfs -o size=4m tmpfs {mount} && exec"],
    )
    try:
        s = served.session()
        status, doc, stored = 201, None, []
        for i in range(80):
            image = jpeg_bytes(noise_image(200, 150, seed=i), 100)
            status, _, doc = served.upload(s, image, unposed_meta(200, 150))
            if status != 201:
                break
            stored.append(doc["id"])
        assert status == 507 and doc["error"]["code"] == "insufficient_storage", (status, doc)
        assert "disk is full" in doc["error"]["message"] and "/" not in doc["error"]["message"].split("disk")[0]
        pose = np.eye(4).ravel().tolist()
        for _ in range(3):  # the coach's state write fails on the full disk; the phone still gets its instruction
            status, _, doc = served.call(
                "POST", f"/api/v1/sessions/{s['id']}/guidance", {"world_from_cam": pose}, s["token"]
            )
            assert status == 200 and "steps" in doc, doc
            time.sleep(0.6)
        st, _, state = served.call("GET", f"/api/v1/sessions/{s['id']}", token=s["token"])
        assert st == 200 and state["view_count"] == len(stored)
    finally:
        served.stop()


# ---------------------------------------------------------------- 5. hygiene


def test_headers_and_permissions(served):
    s = served.session()
    status, _, doc = served.upload(s, jpeg_bytes(noise_image()), unposed_meta())
    assert status == 201
    token = s["token"]
    for path in (
        f"/api/v1/sessions/{s['id']}/views/{doc['id']}/thumb.jpg",
        f"/api/v1/sessions/{s['id']}/views/{doc['id']}/image",
        f"/api/v1/sessions/{s['id']}/pair.svg",
        f"/api/v1/sessions/{s['id']}/pair.png",
        f"/api/v1/sessions/{s['id']}",
    ):
        st, headers, _ = served.call("GET", path, token=token, raw=True)
        assert st == 200 and headers["Cache-Control"] == "private, no-store" and "Expires" not in headers, path
    for path in ("/", "/client/"):
        st, headers, _ = served.call("GET", path, raw=True)
        assert st == 200 and "default-src 'self'" in headers["Content-Security-Policy"], path
        assert "script-src 'self'" in headers["Content-Security-Policy"]
    st, headers, _ = served.call("GET", "/api/v1/health", raw=True)
    assert ("Strict-Transport-Security" in headers) == served.https
    st, headers, _ = served.call("GET", "/api/v1/health", headers={"Host": "localhost"}, raw=True)
    assert "Strict-Transport-Security" not in headers  # it would stick to localhost and break --http there later
    data = served.data
    assert os.stat(data).st_mode & 0o777 == 0o700
    for path in [data / "vantage.sqlite3", *(data / "sessions" / s["id"]).rglob("*")]:
        if path.is_file():
            assert os.stat(path).st_mode & 0o077 == 0, path
