"""Recommendation jobs through the API with the real pipeline (run_recommendation in a worker process, a plug-in
ONNX scorer, real MPIs): the scene the server writes from phone uploads, progress, results, final-mode guidance,
409 while running, cancellation, and a job interrupted by a restart."""

from __future__ import annotations

import time

import numpy as np
import pytest

from recommend_fixtures import build_thirds_model
from server.app import create_app
from server.app.jobs import RESTART_REASON
from server.app.simphone import multipart, synthetic_uploads
from server.pipeline.scene import read_scene

FAST = {"planes": 6, "scoring_width": 64, "refine_budget": 8, "top_k": 3, "show_progress": False}


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return str(build_thirds_model(tmp_path_factory.mktemp("model") / "thirds.onnx"))


def make_app(data, model, **config):
    return create_app({"DATA_DIR": data, "RECOMMEND_OPTIONS": {**FAST, "aesthetic_model": model}, **config})


def new_session(client):
    s = client.post("/api/v1/sessions", json={"n_views": 4}).get_json()
    return s, {"Authorization": f"Bearer {s['token']}"}


def upload_all(client, s, auth, uploads):
    for image, meta in uploads:
        r = client.post(f"/api/v1/sessions/{s['id']}/views", headers=auth, data=multipart(image, meta))
        assert r.status_code == 201, r.get_json()


def wait_job(client, s, auth, job_id, until=("done", "failed", "cancelled"), timeout=240, seen=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/api/v1/sessions/{s['id']}/jobs/{job_id}", headers=auth).get_json()
        if seen is not None:
            seen.append((job["state"], job["stage"], job["fraction"]))
        if job["state"] in until:
            return job
        time.sleep(0.2)
    raise AssertionError(f"job still {job['state']} after {timeout} s")


@pytest.fixture(scope="module")
def done(tmp_path_factory, model):
    root = tmp_path_factory.mktemp("server-job")
    uploads = synthetic_uploads(root / "synthetic", n_views=6, width=128, height=96)
    app = make_app(root / "data", model)
    client = app.test_client()
    s, auth = new_session(client)
    upload_all(client, s, auth, uploads)
    r = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth)
    assert r.status_code == 202
    job_id = r.get_json()["job_id"]
    again = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth)
    seen = []
    job = wait_job(client, s, auth, job_id, seen=seen)
    yield {
        "app": app,
        "client": client,
        "s": s,
        "auth": auth,
        "job": job,
        "job_id": job_id,
        "seen": seen,
        "again": again,
        "uploads": uploads,
        "root": root,
    }
    app.extensions["vantage"].close()


def test_job_runs_to_done_with_progress(done):
    assert done["job"]["state"] == "done", done["job"]
    assert done["job"]["fraction"] == 1.0 and done["job"]["error"] is None
    stages = {stage for state, stage, _ in done["seen"] if state == "running"}
    assert len(stages) >= 2, stages  # progress from the pipeline's callbacks reached the jobs table
    fractions = [f for state, _, f in done["seen"] if state == "running"]
    assert any(0 < f < 1 for f in fractions), fractions


def test_second_start_while_running_is_409(done):
    r = done["again"]
    assert r.status_code == 409 and r.get_json()["error"]["code"] == "job_running"


def test_scene_written_from_the_phone_uploads(done):
    v = done["app"].extensions["vantage"]
    scene = read_scene(v.storage.job_dir(done["s"]["id"], done["job_id"]) / "input")
    truth = read_scene(done["root"] / "synthetic")
    assert scene.source == "ar" and scene.units == "metric" and len(scene.views) == len(truth.views)
    for got, want, (_, meta) in zip(scene.views, truth.views, done["uploads"]):
        assert np.allclose(got.cam_from_world, want.cam_from_world, atol=1e-6)  # world_from_cam GL -> OpenCV
        assert np.allclose(got.camera.K, want.camera.K, atol=1e-6)  # projection -> K
        assert got.ar_world_from_cam == pytest.approx(meta["world_from_cam"])  # kept as sent


def test_results_are_served(done):
    client, s, auth = done["client"], done["s"], done["auth"]
    base = f"/api/v1/sessions/{s['id']}/recommendation"
    doc = client.get(base, headers=auth).get_json()
    assert doc["format"] == "vantage.result/1" and len(doc["top"]) == 3
    assert len(doc["best"]["ar_world_from_cam"]) == 16
    for name, mimetype in [
        ("heatmap.png", "image/png"),
        ("best.png", "image/png"),
        ("top.png", "image/png"),
        ("report.html", "text/html"),
    ]:
        r = client.get(f"{base}/{name}", headers=auth)
        assert r.status_code == 200 and r.mimetype == mimetype and len(r.data) > 100
    state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()
    assert state["job"]["state"] == "done"
    assert state["recommendation"]["best"]["overall"] == doc["best"]["overall"]
    assert len(state["recommendation"]["top"]) == 3


def test_final_mode_guides_to_the_recommended_pose(done):
    """Final mode guides to the result's target: the best move, or (keep_photo) the kept photo's pose."""
    client, s, auth = done["client"], done["s"], done["auth"]
    rec = done["client"].get(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()
    best = rec["target"]
    url = f"/api/v1/sessions/{s['id']}/guidance"
    start = done["uploads"][0][1]["world_from_cam"]
    out = client.post(url, headers=auth, json={"world_from_cam": start, "mode": "final"}).get_json()
    M_best = np.asarray(best["ar_world_from_cam"]).reshape(4, 4).T
    M_start = np.asarray(start).reshape(4, 4).T
    assert out["mode"] == "final" and out["target"] == ("photo" if rec["decision"] == "keep_photo" else "best")
    assert out["position_error_m"] == pytest.approx(np.linalg.norm(M_best[:3, 3] - M_start[:3, 3]), abs=0.02)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 5:
        out = client.post(
            url, headers=auth, json={"world_from_cam": best["ar_world_from_cam"], "mode": "final"}
        ).get_json()
        if out["capture"]:
            break
        time.sleep(0.05)
    assert out["capture"] and out["aligned"]


def test_cancel_a_running_job(tmp_path, model, done):
    app = make_app(tmp_path / "data", model)
    try:
        client = app.test_client()
        s, auth = new_session(client)
        upload_all(client, s, auth, done["uploads"])
        job_id = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()["job_id"]
        wait_job(client, s, auth, job_id, until=("running",), timeout=60)
        r = client.post(f"/api/v1/sessions/{s['id']}/jobs/{job_id}/cancel", headers=auth)
        assert r.status_code == 202 and r.get_json()["cancel_requested"] is True
        job = wait_job(client, s, auth, job_id, timeout=60)
        assert job["state"] == "cancelled", job
        r = client.post(f"/api/v1/sessions/{s['id']}/jobs/{job_id}/cancel", headers=auth)
        assert r.status_code == 409 and r.get_json()["error"]["code"] == "job_finished"
        assert client.get(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).status_code == 404
    finally:
        app.extensions["vantage"].close()


def test_a_job_interrupted_by_a_restart_is_failed_and_can_run_again(tmp_path, model, done):
    data = tmp_path / "data"
    app = make_app(data, model, RECOMMEND_FUNCTION="vantage_no_pipeline:run")
    client = app.test_client()
    s, auth = new_session(client)
    upload_all(client, s, auth, done["uploads"][:3])
    v = app.extensions["vantage"]
    with v.db.transaction() as conn:  # as a server that died mid-job leaves it
        conn.execute(
            "INSERT INTO jobs (id, session_id, kind, state, stage, fraction, created, started)"
            " VALUES (?, ?, 'recommendation', 'running', 'mpi', 0.4, ?, ?)",
            ("f" * 32, s["id"], time.time(), time.time()),
        )
    app.extensions["vantage"].close()

    app = make_app(data, model, RECOMMEND_FUNCTION="vantage_no_pipeline:run")
    try:
        client = app.test_client()
        job = client.get(f"/api/v1/sessions/{s['id']}/jobs/{'f' * 32}", headers=auth).get_json()
        assert job["state"] == "failed" and job["error"] == RESTART_REASON and job["fraction"] == 0.4
        state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()
        assert state["view_count"] == 3 and state["job"]["error"] == RESTART_REASON
        rerun = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth)
        assert rerun.status_code == 202
        job = wait_job(client, s, auth, rerun.get_json()["job_id"], timeout=60)
        assert job["state"] == "failed" and "not available" in job["error"]  # a clear message, not a crash
    finally:
        app.extensions["vantage"].close()


def test_unposed_views_go_to_the_pipeline_as_photos(tmp_path, model, done):
    """Degraded phone mode (no AR poses): the job hands the pipeline a folder of photos."""
    app = make_app(tmp_path / "data", model, RECOMMEND_FUNCTION="vantage_no_pipeline:run")
    try:
        client = app.test_client()
        s, auth = new_session(client)
        for image, meta in done["uploads"][:3]:
            meta = {"width": meta["width"], "height": meta["height"]}
            assert (
                client.post(f"/api/v1/sessions/{s['id']}/views", headers=auth, data=multipart(image, meta)).status_code
                == 201
            )
        job_id = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()["job_id"]
        wait_job(client, s, auth, job_id, timeout=60)
        folder = app.extensions["vantage"].storage.job_dir(s["id"], job_id) / "input"
        assert not (folder / "scene.json").exists()
        assert sorted(p.name for p in (folder / "images").iterdir()) == ["view0000.jpg", "view0001.jpg", "view0002.jpg"]
    finally:
        app.extensions["vantage"].close()


def test_an_unknown_job_option_is_a_400_naming_it(tmp_path, model, done):
    """Job options are checked against the configuration tree (server.pipeline.options.job_options): an option that
    does not exist, or one only the server may set, is a 400 naming it, and no job is created."""
    app = make_app(tmp_path / "data", model, RECOMMEND_FUNCTION="vantage_no_pipeline:run")
    try:
        client = app.test_client()
        s, auth = new_session(client)
        upload_all(client, s, auth, done["uploads"][:3])
        url = f"/api/v1/sessions/{s['id']}/recommendation"
        for body, name in [
            ({"top_k": 3, "plnaes": 16}, "plnaes"),
            ({"planes": 16}, "planes"),
            ({"aesthetic_model": "/etc/passwd"}, "aesthetic_model"),
        ]:
            r = client.post(url, headers=auth, json=body)
            assert r.status_code == 400, (body, r.get_json())
            error = r.get_json()["error"]
            assert error["code"] == "unknown_option" and repr(name) in error["message"], error
            assert "top_k" in error["message"] and "input" in error["message"]  # it says what a job takes
        r = client.post(url, headers=auth, json={"top_k": 0})
        assert r.status_code == 400 and r.get_json()["error"]["code"] == "invalid_top_k"
        assert app.extensions["vantage"].db.one("SELECT COUNT(*) AS n FROM jobs")["n"] == 0
        assert client.post(url, headers=auth, json={"top_k": 3, "input": "views"}).status_code == 202
    finally:
        app.extensions["vantage"].close()


def test_the_job_process_refuses_an_unknown_option_the_same_way():
    from server.app.worker import accepted_options
    from server.pipeline.options import UnknownOption

    def pipeline(input_path, out_dir, *, top_k=6, progress=None, cancel=None):
        return {}

    assert accepted_options(pipeline, {"top_k": 3, "show_progress": False}) == {"top_k": 3, "show_progress": False}
    with pytest.raises(UnknownOption, match="'x'"):
        accepted_options(lambda a, b, **kw: None, {"x": 1})
