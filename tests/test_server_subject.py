"""The user's marks of the subject through the API: stored in the scene frame, counted in the session's state,
written into the job's scene.json, used by the recommender, cleared on request; bad input is a JSON 4xx that
stores nothing."""

from __future__ import annotations

import numpy as np
import pytest

from guidance.frames import cam_from_world_from_webxr
from server.app.simphone import synthetic_uploads
from server.pipeline.scene import read_scene
from test_server_jobs import make_app, model, new_session, upload_all, wait_job  # noqa: F401  (model: a fixture)


@pytest.fixture(scope="module")
def marked(tmp_path_factory, model):  # noqa: F811
    root = tmp_path_factory.mktemp("marked")
    uploads = synthetic_uploads(root / "synthetic", n_views=6, width=128, height=96)
    app = make_app(root / "data", model)
    client = app.test_client()
    s, auth = new_session(client)
    upload_all(client, s, auth, uploads)
    url = f"/api/v1/sessions/{s['id']}/subject"
    replies = [client.post(url, headers=auth, json={"world_from_cam": uploads[i][1]["world_from_cam"]}) for i in (0, 5)]
    r = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth)
    assert r.status_code == 202, r.get_json()
    job = wait_job(client, s, auth, r.get_json()["job_id"])
    yield {
        "app": app,
        "client": client,
        "s": s,
        "auth": auth,
        "url": url,
        "uploads": uploads,
        "replies": replies,
        "job": job,
        "job_id": r.get_json()["job_id"],
    }
    app.extensions["vantage"].close()


def test_marks_are_counted_and_reach_the_jobs_scene(marked):
    first, second = marked["replies"]
    assert first.status_code == 201 and first.get_json()["marks"] == 1
    assert second.status_code == 201 and second.get_json()["marks"] == 2
    c, s, auth = marked["client"], marked["s"], marked["auth"]
    assert c.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()["subject_marks"] == 2
    assert marked["job"]["state"] == "done", marked["job"]["error"]
    v = marked["app"].extensions["vantage"]
    scene = read_scene(v.storage.job_dir(s["id"], marked["job_id"]) / "input")
    want = [cam_from_world_from_webxr(marked["uploads"][i][1]["world_from_cam"])[:3] for i in (0, 5)]
    np.testing.assert_allclose(scene.extra["subject"]["marks"], want, atol=1e-9)
    result = c.get(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()
    assert result["subject"]["source"] == "marked", result["subject"]  # the recommender used the marks


def test_bad_marks_are_refused_and_store_nothing(marked):
    c, s, auth, url = marked["client"], marked["s"], marked["auth"], marked["url"]
    squashed = [2.0 if i in (0, 5, 10) else 0.0 for i in range(16)]
    squashed[15] = 1.0
    for body, field in (
        ({}, "world_from_cam"),
        ({"world_from_cam": [1, 2, 3]}, "world_from_cam"),
        ({"world_from_cam": squashed}, "world_from_cam"),
        ({"world_from_cam": marked["uploads"][0][1]["world_from_cam"], "ar_session": ""}, "ar_session"),
    ):
        r = c.post(url, headers=auth, json=body)
        assert r.status_code == 400 and field in r.get_json()["error"]["message"], (body, r.get_json())
    assert c.post(url, json={"world_from_cam": squashed}).status_code == 401
    assert c.post("/api/v1/sessions/nope/subject", headers=auth, json={}).status_code in (401, 404)
    assert c.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()["subject_marks"] == 2


def test_clearing_forgets_the_marks(tmp_path, model):  # noqa: F811
    app = make_app(tmp_path / "data", model)
    c = app.test_client()
    s, auth = new_session(c)
    url = f"/api/v1/sessions/{s['id']}/subject"
    pose = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0.1, 1.5, -0.2, 1.0]
    assert c.post(url, headers=auth, json={"world_from_cam": pose}).get_json()["marks"] == 1
    r = c.delete(url, headers=auth)
    assert r.status_code == 200 and r.get_json() == {"marks": 0, "subject": None}
    assert c.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()["subject_marks"] == 0
    app.extensions["vantage"].close()
