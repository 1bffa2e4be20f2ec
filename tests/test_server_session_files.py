"""A session's job files (its inputs, results and the cache of its MPIs and triangulated points) live in the
session's folder and go with the session; each job gets its share of the machine's memory."""

from __future__ import annotations

import time

from recommend_fixtures import build_thirds_model
from server.app import create_app
from server.app.simphone import multipart, synthetic_uploads
from server.pipeline import cache
from server.pipeline.budget import default_memory_gb

FAST = {"planes": 6, "scoring_width": 64, "refine_budget": 4, "top_k": 2, "show_progress": False}


def test_a_sessions_job_files_are_removed_with_it(tmp_path):
    model = str(build_thirds_model(tmp_path / "thirds.onnx"))
    uploads = synthetic_uploads(tmp_path / "synthetic", n_views=5, width=96, height=72)
    app = create_app(
        {"DATA_DIR": tmp_path / "data", "RECOMMEND_OPTIONS": {**FAST, "aesthetic_model": model}, "JOB_WORKERS": 2}
    )
    try:
        client = app.test_client()
        s = client.post("/api/v1/sessions", json={"n_views": 4}).get_json()
        auth = {"Authorization": f"Bearer {s['token']}"}
        for image, meta in uploads:
            assert (
                client.post(f"/api/v1/sessions/{s['id']}/views", headers=auth, data=multipart(image, meta)).status_code
                == 201
            )
        doc = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()
        assert doc["estimate"]["text"].startswith("5 photos at 96x72") and doc["estimate"]["seconds"] > 0
        v = app.extensions["vantage"]
        options = v.jobs._resource_options(s["id"])
        session_dir = v.storage.session_dir(s["id"])
        assert options["cache_dir"] == str(session_dir / "cache")
        assert abs(options["memory_gb"] - default_memory_gb(1) / 2) < 1e-2  # 2 workers: half of the safe share each
        job_id = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()["job_id"]
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            job = client.get(f"/api/v1/sessions/{s['id']}/jobs/{job_id}", headers=auth).get_json()
            if job["state"] in ("done", "failed", "cancelled"):
                break
            time.sleep(0.2)
        assert job["state"] == "done", job
        entries = cache.entries(session_dir / "cache")
        assert any(e.path.name.startswith("mpi-") for e in entries), entries  # the MPIs went to the session's cache
        user_cache = cache.cache_root()
        assert not any(str(s["id"]) in str(e.path) for e in cache.entries(user_cache))
        assert client.delete(f"/api/v1/sessions/{s['id']}", headers=auth).status_code == 200
        assert not session_dir.exists()
    finally:
        v.close()
