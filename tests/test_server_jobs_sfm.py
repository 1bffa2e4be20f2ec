"""A server job on unposed phone photos runs structure from motion: its progress moves in the jobs table while
pycolmap works, and a cancel during SfM ends the job as cancelled within seconds, with no process left behind
(the job's worker and its pycolmap child both end; nothing is SIGKILLed after the grace period)."""

from __future__ import annotations

import time

import pytest

from process_tree import cmdline, descendants, pycolmap_children, wait_gone
from recommend_fixtures import build_thirds_model
from server.app.simphone import multipart, synthetic_uploads
from test_server_jobs import make_app, new_session, wait_job

CANCEL_WITHIN_S = 5.0


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return str(build_thirds_model(tmp_path_factory.mktemp("model") / "thirds.onnx"))


def _upload_unposed(client, s, auth, uploads):
    for image, meta in uploads:
        meta = {"width": meta["width"], "height": meta["height"]}  # no AR pose: the job runs SfM
        r = client.post(f"/api/v1/sessions/{s['id']}/views", headers=auth, data=multipart(image, meta))
        assert r.status_code == 201, r.get_json()


def test_progress_moves_during_sfm_and_a_cancel_ends_the_job_at_once(tmp_path, model):
    uploads = synthetic_uploads(tmp_path / "synthetic", n_views=12, width=320, height=240)
    app = make_app(tmp_path / "data", model, CANCEL_GRACE_S=30)  # (a kill after the grace would not count)
    try:
        client = app.test_client()
        before = set(descendants())  # (processes this test process had already, e.g. a resource tracker of its own)
        s, auth = new_session(client)
        _upload_unposed(client, s, auth, uploads)
        job_id = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()["job_id"]
        url = f"/api/v1/sessions/{s['id']}/jobs/{job_id}"
        seen, children = [], []
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            job = client.get(url, headers=auth).get_json()
            assert job["state"] in ("queued", "running"), job
            children = [p for p in pycolmap_children() if p not in before]  # (not other tests' spawn children)
            if job["stage"] == "poses" and children:
                seen.append(job["fraction"])
                if len(set(seen)) >= 3:  # the stage's start and two moves of SfM's progress
                    break
            time.sleep(0.05)
        else:
            raise AssertionError(f"SfM progress never moved twice: {seen}")
        assert seen == sorted(seen) and job["stage"] == "poses"
        # the job's worker, its pycolmap child and the worker's multiprocessing resource tracker
        processes = [p for p in descendants() if p not in before]
        assert any(p in processes for p in children)

        t0 = time.monotonic()
        r = client.post(f"{url}/cancel", headers=auth)
        assert r.status_code == 202
        job = wait_job(client, s, auth, job_id, timeout=60)
        elapsed = time.monotonic() - t0
        assert job["state"] == "cancelled" and job["error"] is None, job
        print(f"SfM fractions seen {seen}; cancelled after {elapsed:.2f} s")
        assert elapsed < CANCEL_WITHIN_S, elapsed
        assert wait_gone(children, 0.0) == []  # the pycolmap child went before the job was marked cancelled
        left = wait_gone(processes, 2.0)
        assert left == [], [cmdline(p) for p in left]
    finally:
        app.extensions["vantage"].close()
