"""Issue 20: recommendation jobs on the queue backend, with a real redis-server (started here on a free loopback port
in a temp folder), a real `vantage serve --queue` and real `vantage worker` subprocesses, on the smallest synthetic
sessions the pipeline accepts (6 posed views, 96x72, no novel views). No mock of Redis or of the queue."""

from __future__ import annotations

import http.client
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from queue_fixtures import REPO, RedisServer, Worker
from server.app.simphone import synthetic_uploads
from test_server_hardening import Serve, wait_for

pytestmark = pytest.mark.skipif(
    shutil.which("redis-server") is None,
    reason="redis-server not found (Debian: apt-get install redis-server; .ci/run does)",
)
JOB = {"no_synthesis": True}
ENDED = ("done", "failed", "cancelled")


class QServe(Serve):
    """`vantage serve` driven over one keep-alive connection: polling jobs must not trip the front end's cap on new
    connections per address (4 a second)."""

    _c = None

    def call(self, method, path, body=None, token=None, source="127.0.0.1", headers=None, raw=False):
        h = dict(headers or {})
        if body is not None and not isinstance(body, bytes):
            body = json.dumps(body).encode()
            h.setdefault("Content-Type", "application/json")
        if token:
            h["Authorization"] = f"Bearer {token}"
        for attempt in range(2):
            if self._c is None:
                self._c = self.conn(source)
            try:
                self._c.request(method, path, body=body, headers=h)
                r = self._c.getresponse()
                data = r.read()
                return r.status, dict(r.getheaders()), (data if raw else json.loads(data or b"null"))
            except (http.client.HTTPException, OSError):
                self._c.close()
                self._c = None
                if attempt:
                    raise


@pytest.fixture(scope="module")
def uploads(tmp_path_factory):
    return synthetic_uploads(tmp_path_factory.mktemp("synthetic") / "scene", n_views=6, width=96, height=72)


@pytest.fixture
def redis_server(tmp_path):
    server = RedisServer(tmp_path / "redis")
    yield server
    server.stop()


def new_session(served: Serve, uploads) -> dict:
    s = served.session()
    for image, meta in uploads:
        assert served.upload(s, image, meta)[0] == 201
    return s


def start_job(served: Serve, s: dict) -> str:
    status, _, doc = served.call("POST", f"/api/v1/sessions/{s['id']}/recommendation", JOB, s["token"])
    assert status == 202, doc
    return doc["job_id"]


def job(served: Serve, s: dict, job_id: str) -> dict:
    status, _, doc = served.call("GET", f"/api/v1/sessions/{s['id']}/jobs/{job_id}", token=s["token"])
    assert status == 200, doc
    return doc


def wait_state(served, s, job_id, states=ENDED, timeout=90) -> dict:
    return wait_for(lambda: (j := job(served, s, job_id))["state"] in states and j, timeout)


def job_dir(data: Path, s: dict, job_id: str) -> Path:
    return data / "sessions" / s["id"] / "jobs" / job_id


def assert_published_once(data: Path, s: dict, job_id: str) -> None:
    folder = job_dir(data, s, job_id)
    assert sorted(p.name for p in folder.iterdir()) == ["input", "result"]  # no attempt left behind
    names = sorted(p.name for p in (folder / "result").iterdir())
    assert {"result.json", "best.png", "heatmap.png", "report.html"} <= set(names), names
    assert ".partial" not in names


def test_two_workers_six_jobs_all_complete_once(tmp_path, uploads):
    """Redis with a password; two workers; six jobs: each done once, by one of them, its result served; the
    password appears nowhere in what the server and the workers print."""
    redis = RedisServer(tmp_path / "redis", password="s3cret-pass")
    data = tmp_path / "data"
    served = QServe(data, "--queue", redis.url)
    workers = []
    try:
        workers = [Worker(redis.url, data, f"w{i}", "--lease-s", "6") for i in (1, 2)]
        sessions = [new_session(served, uploads) for _ in range(6)]
        jobs = [(s, start_job(served, s)) for s in sessions]
        ended = [wait_state(served, s, j, timeout=150) for s, j in jobs]
        assert [e["state"] for e in ended] == ["done"] * 6, ended
        assert {e["worker"] for e in ended} == {"w1", "w2"}, ended  # both took jobs
        for (s, j), e in zip(jobs, ended):
            assert e["attempts"] == 1 and e["backend"] == "queue" and e["fraction"] == 1.0
            assert sum(w.count(rf"job {j}: done") for w in workers) == 1
            assert sum(w.count(rf"job {j}: attempt \d of \d on") for w in workers) == 1
            status, _, doc = served.call("GET", f"/api/v1/sessions/{s['id']}/recommendation", token=s["token"])
            assert status == 200 and doc["format"] == "vantage.result/1"
            assert_published_once(data, s, j)
        printed = "".join(served.lines) + "".join(w.log for w in workers)
        assert "s3cret-pass" not in printed and "redis://:***@127.0.0.1" in printed
    finally:
        for w in workers:
            w.stop()
        served.stop()
        redis.stop()


def test_sigkill_mid_job_completes_on_the_other_worker_once(tmp_path, uploads, redis_server):
    data = tmp_path / "data"
    served = QServe(data, "--queue", redis_server.url)
    workers = []
    try:
        workers = {name: Worker(redis_server.url, data, name, "--lease-s", "4") for name in ("w1", "w2")}
        s = new_session(served, uploads)
        job_id = start_job(served, s)
        running = wait_for(
            lambda: (j := job(served, s, job_id))["state"] == "running" and j["fraction"] > 0 and j, 60, step=0.1
        )
        victim = workers[running["worker"]]
        other = workers["w2" if victim.name == "w1" else "w1"]
        victim.kill()
        ended = wait_state(served, s, job_id)
        assert ended["state"] == "done", ended
        assert ended["worker"] == other.name and ended["attempts"] == 2
        assert other.count(rf"job {job_id}: done") == 1 and victim.count(rf"job {job_id}: done") == 0
        assert_published_once(data, s, job_id)
        status, _, doc = served.call("GET", f"/api/v1/sessions/{s['id']}/recommendation", token=s["token"])
        assert status == 200 and doc["format"] == "vantage.result/1"
        time.sleep(1.5)  # the killed run's pipeline process went with its worker (nothing writes there any more)
        assert_published_once(data, s, job_id)
    finally:
        for w in workers.values():
            w.stop()
        served.stop()


def test_no_worker_then_cancel_a_queued_and_a_running_job(tmp_path, uploads, redis_server):
    """With no worker the jobs stay queued and say so; a queued job is cancelled at once, a running one stops."""
    data = tmp_path / "data"
    served = QServe(data, "--queue", redis_server.url)
    worker = None
    try:
        a, b = new_session(served, uploads), new_session(served, uploads)
        job_a, job_b = start_job(served, a), start_job(served, b)
        waiting = wait_for(
            lambda: "no worker is connected" in (job(served, a, job_a)["note"] or "") and job(served, a, job_a), 10
        )
        assert waiting["state"] == "queued" and waiting["note"].startswith("no worker has picked it up yet")
        time.sleep(2)
        assert job(served, b, job_b)["state"] == "queued"
        status, _, doc = served.call("POST", f"/api/v1/sessions/{b['id']}/jobs/{job_b}/cancel", {}, b["token"])
        assert status == 202, doc
        assert wait_state(served, b, job_b, timeout=10)["state"] == "cancelled"

        worker = Worker(redis_server.url, data, "w1", "--lease-s", "4")
        wait_for(lambda: job(served, a, job_a)["state"] == "running", 60, step=0.1)
        status, _, doc = served.call("POST", f"/api/v1/sessions/{a['id']}/jobs/{job_a}/cancel", {}, a["token"])
        assert status == 202 and doc["cancel_requested"] is True
        ended = wait_state(served, a, job_a, timeout=30)
        assert ended["state"] == "cancelled" and ended["worker"] == "w1", ended
        assert worker.count(rf"job {job_b}: attempt \d of \d on") == 0  # the cancelled queued job never ran
        assert served.call("GET", f"/api/v1/sessions/{a['id']}/recommendation", token=a["token"])[0] == 404
        assert not (job_dir(data, a, job_a) / "result").exists()
        assert not (job_dir(data, a, job_a) / "attempts").exists()
    finally:
        if worker is not None:
            worker.stop()
        served.stop()


def test_redis_stopped_mid_job_503_then_recovery(tmp_path, uploads, redis_server):
    data = tmp_path / "data"
    served = QServe(data, "--queue", redis_server.url)
    worker = None
    try:
        worker = Worker(redis_server.url, data, "w1", "--lease-s", "6")
        a, b = new_session(served, uploads), new_session(served, uploads)
        job_a = start_job(served, a)
        wait_for(lambda: job(served, a, job_a)["state"] == "running", 60, step=0.1)
        redis_server.stop()
        status, headers, doc = served.call("POST", f"/api/v1/sessions/{b['id']}/recommendation", JOB, b["token"])
        assert status == 503 and doc["error"]["code"] == "queue_unreachable", doc
        assert int(headers["Retry-After"]) > 0 and "nothing stored is lost" in doc["error"]["message"]
        status, _, state = served.call("GET", f"/api/v1/sessions/{b['id']}", token=b["token"])
        assert status == 200 and state["view_count"] == 6 and state["job"] is None  # kept; no half-made job
        assert wait_for(lambda: "unreachable" in (job(served, a, job_a)["note"] or ""), 10)
        time.sleep(2)
        redis_server.start()
        ended = wait_state(served, a, job_a)
        assert ended["state"] == "done" and ended["attempts"] == 1, ended  # the same attempt went on
        assert_published_once(data, a, job_a)
        job_b = start_job(served, b)
        assert wait_state(served, b, job_b)["state"] == "done"
        assert_published_once(data, b, job_b)
    finally:
        if worker is not None:
            worker.stop()
        served.stop()


def test_server_restart_mid_job_picks_the_job_up_again(tmp_path, uploads, redis_server):
    """Queue jobs live on in Redis and on the workers: a restarted server mirrors the running job to its end (only
    local-backend jobs are "interrupted by a server restart")."""
    data = tmp_path / "data"
    served = QServe(data, "--queue", redis_server.url)
    worker = None
    try:
        worker = Worker(redis_server.url, data, "w1", "--lease-s", "6")
        s = new_session(served, uploads)
        job_id = start_job(served, s)
        wait_for(lambda: job(served, s, job_id)["state"] == "running", 60, step=0.1)
        served.stop()
        served = QServe(data, "--queue", redis_server.url)
        ended = wait_state(served, s, job_id)
        assert ended["state"] == "done" and ended["attempts"] == 1 and ended["worker"] == "w1", ended
        assert_published_once(data, s, job_id)
    finally:
        if worker is not None:
            worker.stop()
        served.stop()


def test_three_failures_fail_with_the_last_reason_and_forged_messages_run_nothing(tmp_path, uploads, redis_server):
    """A job whose process dies each time is tried 3 times, then failed with the last reason. Messages that are
    not ours (pickled, an unregistered task, a path outside the data folder) run nothing, and the worker goes on."""
    import pickle

    import redis as redis_py

    from server.app.taskqueue import QUEUE, TASK, celery_app

    data = tmp_path / "data"
    served = QServe(data, "--queue", redis_server.url)
    worker = None
    try:
        worker = Worker(redis_server.url, data, "w1", "--pipeline", "queue_fixtures:crash")
        s = new_session(served, uploads)
        job_id = start_job(served, s)
        ended = wait_state(served, s, job_id, timeout=60)
        assert ended["state"] == "failed" and ended["attempts"] == 3, ended
        assert ended["error"] == "the job's process exited unexpectedly (exit code 7)"
        assert worker.count(rf"job {job_id}: attempt \d of \d on") == 3

        marker = tmp_path / "pwned"
        app = celery_app(redis_server.url)
        app.send_task("os.system", args=[f"touch {marker}"], queue=QUEUE)  # a task no worker registers
        app.send_task(TASK, args=[f"touch {marker}"], queue=QUEUE, serializer="pickle")  # refused: not JSON
        app.send_task(
            TASK,
            args=[
                {
                    "format": "vantage.job/1",
                    "job": "a" * 32,
                    "session": "b" * 32,
                    "input": "../../../../etc",
                    "options": {"aesthetic_model": "/etc/passwd"},
                }
            ],
            queue=QUEUE,
        )
        client = redis_py.Redis.from_url(redis_server.url)
        client.lpush(QUEUE, pickle.dumps({"not": "a celery message"}))
        wait_for(lambda: worker.count("refused a message") >= 1, 20)
        wait_for(lambda: worker.count("starting it again") >= 1 and worker.count("ready") >= 2, 30)
        assert not marker.exists() and worker.proc.poll() is None, worker.log[-4000:]
        assert worker.count("unregistered task") >= 1, worker.log[-3000:]
        assert worker.count("Refusing to deserialize untrusted content of type pickle") >= 1
        # and the worker still takes jobs (this one fails fast, through the same crash pipeline)
        s2 = new_session(served, uploads)
        again = start_job(served, s2)
        assert wait_state(served, s2, again, timeout=60)["attempts"] == 3
        assert not marker.exists()
    finally:
        if worker is not None:
            worker.stop()
        served.stop()


def test_a_worker_on_another_data_folder_says_so(tmp_path, uploads, redis_server):
    """A worker whose --data is not the server's folder does not run the job on nothing: 3 attempts, then failed
    with a reason that names the mistake."""
    data, elsewhere = tmp_path / "data", tmp_path / "not-shared"
    (elsewhere / "sessions").mkdir(parents=True)
    served = QServe(data, "--queue", redis_server.url)
    worker = None
    try:
        worker = Worker(redis_server.url, elsewhere, "w1")
        s = new_session(served, uploads)
        job_id = start_job(served, s)
        ended = wait_state(served, s, job_id, timeout=60)
        assert ended["state"] == "failed" and ended["attempts"] == 3, ended
        assert "not in the data folder of worker w1" in ended["error"] and str(tmp_path) not in ended["error"]
        assert not (elsewhere / "sessions" / s["id"]).exists()  # it wrote nothing there
    finally:
        if worker is not None:
            worker.stop()
        served.stop()


# ---------------------------------------------------------------- the claim layer and the command line


def test_claim_layer_exactly_once(redis_server):
    """The Lua claim layer alone: a copy delivered while the lease lives is dropped, an expired lease is taken over
    (an attempt counted), only the attempt holding the job commits, and only once."""
    from server.app.claims import JobClaims
    from server.app.taskqueue import redis_client

    claims = JobClaims(redis_client(redis_server.url))
    job_id = "c" * 32
    claims.queued(job_id, {"format": "vantage.job/1"})
    first = claims.claim(job_id, "w1", "a" * 16, lease_s=1.0)
    assert (first.outcome, first.attempt) == ("claimed", 1)
    assert claims.claim(job_id, "w2", "b" * 16, lease_s=1.0).outcome == "leased"
    assert claims.renew(job_id, "a" * 16, 0.2) == 0
    time.sleep(0.4)  # w1 went silent: its lease ran out
    second = claims.claim(job_id, "w2", "b" * 16, lease_s=5.0)
    assert (second.outcome, second.attempt) == ("claimed", 2)
    assert claims.renew(job_id, "a" * 16, 5.0) == -1  # w1 is told it lost the job
    assert claims.finish(job_id, "a" * 16, "done", result="attempts/" + "a" * 16) is False
    assert claims.finish(job_id, "b" * 16, "done", result="attempts/" + "b" * 16) is True
    assert claims.finish(job_id, "b" * 16, "done") is False
    assert claims.claim(job_id, "w3", "d" * 16, lease_s=5.0).outcome == "finished"
    st = claims.snapshot([job_id])[job_id]
    assert st.state == "done" and st.worker == "w2" and st.result == "attempts/" + "b" * 16 and not st.leased
    assert "w1" in st.last_error  # why the second attempt was needed


def _cli(*args, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "server", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.parametrize(
    "args, says",
    [
        (["worker", "--queue", "http://x", "--data", "."], "must be a Redis URL"),
        (["worker", "--queue", "redis://:topsecret@127.0.0.1:1/0", "--data", "{data}"], "cannot reach the queue"),
        (["worker", "--queue", "redis://127.0.0.1:1/0", "--data", "/nonexistent"], "not a Vantage data folder"),
        (["worker", "--queue", "redis://127.0.0.1:1/0", "--data", "{data}", "--concurrency", "0"], "at least 1"),
        (["serve", "--queue", "redis://127.0.0.1:6379/zero", "--http"], "must be a number"),
    ],
)
def test_cli_bad_input_is_one_line(tmp_path, args, says):
    (tmp_path / "sessions").mkdir()
    r = _cli(*[a.replace("{data}", str(tmp_path)) for a in args])
    assert r.returncode != 0 and says in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "topsecret" not in r.stderr
