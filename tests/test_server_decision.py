"""Issue 13 on the server: a result with ``"decision": "keep_photo"`` guides the phone back to the kept photo's pose
(``target``), not to ``best``; older results without a target still guide to ``best``; the session summary carries
the decision, the kept photo and the target; a malformed target gives a clear JSON error, never a 500."""

from __future__ import annotations

import json
import time

import jsonschema_rs  # schemathesis's JSON Schema validator
import numpy as np
import pytest

from server.app import create_app
from server.app.openapi import SCHEMAS
from server.app.storage import new_id


@pytest.fixture
def app(tmp_path):
    app = create_app({"DATA_DIR": tmp_path / "data", "GUIDANCE_HZ": 1000, "GUIDANCE_BURST": 1000})
    yield app
    app.extensions["vantage"].close()


@pytest.fixture
def client(app):
    return app.test_client()


def conforms(instance, schema_name: str) -> None:
    """``instance`` is valid under the OpenAPI document's schema (OpenAPI 3.1 schemas are JSON Schema 2020-12)."""
    jsonschema_rs.Draft202012Validator(SCHEMAS[schema_name]).validate(instance)


def new_session(client):
    r = client.post("/api/v1/sessions", json={"n_views": 4})
    assert r.status_code == 201, r.json
    s = r.json
    return s, {"Authorization": f"Bearer {s['token']}"}


def cell_matrix(s, index=0) -> np.ndarray:
    return np.asarray(s["plan"]["cells"][index]["ar_world_from_cam"], dtype=np.float64).reshape(4, 4).T


def column_major(M: np.ndarray) -> list[float]:
    return M.T.ravel().tolist()


def shifted(M: np.ndarray, dx=0.0, dy=0.0, dz=0.0) -> np.ndarray:
    out = M.copy()
    out[:3, 3] += [dx, dy, dz]
    return out


def finish_job(app, s, result: dict | str) -> str:
    """A finished recommendation job whose result.json is ``result``, as the job pool leaves it."""
    v = app.extensions["vantage"]
    job_id = new_id()
    now = time.time()
    with v.db.transaction() as conn:
        conn.execute(
            "INSERT INTO jobs (id, session_id, kind, state, stage, fraction, created, started, finished)"
            " VALUES (?, ?, 'recommendation', 'done', 'done', 1.0, ?, ?, ?)",
            (job_id, s["id"], now, now, now),
        )
    out = v.storage.job_dir(s["id"], job_id) / "result"
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(result if isinstance(result, str) else json.dumps(result))
    with v.db.transaction() as conn:
        conn.execute("UPDATE sessions SET result_job = ? WHERE id = ?", (job_id, s["id"]))
    v.refresh_id(s["id"])
    return job_id


K = [[144.0, 0, 80], [0, 144.0, 60], [0, 0, 1]]
POSE = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 2.0]]


def pose_entry(ar, name=None, index=None, **extra) -> dict:
    out = {"cam_from_world": POSE, "K": K, "width": 160, "height": 120, **extra}
    if name is not None:
        out.update(name=name, index=index)
    if ar is not None:
        out["ar_world_from_cam"] = ar
    return out


def best_entry(ar) -> dict:
    return {
        "overall": 0.51,
        "rating": 6,
        "coverage": 1.0,
        "attributes": {"rule_of_thirds": 0.2},
        "cam_from_world": POSE,
        "K": K,
        "width": 160,
        "height": 120,
        "ar_world_from_cam": ar,
        "viewpoint": {"mean": 0.61, "spread": 0.004},
        "gain": {"mean": 0.004, "sigma": 0.006},
        "subject": {"inside": 1.0, "center": [0.4, 0.5], "size": 0.2, "cuts": False, "placement": 0.8},
    }


def keep_result(best_ar, keep_ar) -> dict:
    kept = pose_entry(keep_ar, "images/view0003.jpg", 3, viewpoint={"mean": 0.607, "spread": 0.003})
    return {
        "format": "vantage.result/1",
        "decision": "keep_photo",
        "best": best_entry(best_ar),
        "best_captured": kept,
        "keep": kept,
        "target": {"kind": "photo", **{k: v for k, v in kept.items() if k not in ("index", "viewpoint")}},
        "why": "No move beats photo 4 by more than the scorer's noise (+0.004 ± 0.006).",
        "subject": {"center": [0.0, 0.0, 2.0], "radius": 0.3, "source": "rays", "points": 200},
        "top": [{"overall": 0.51, "rating": 6, "coverage": 1.0}] * 3,
        "candidates": [{"overall": 0.4, "cam_from_world": POSE, "coverage": 1.0} for _ in range(300)],
        "best_basis": {"name": "images/view0003.jpg", "overall": 0.55, "rating": 6},
    }


def guide(client, s, auth, M: np.ndarray):
    return client.post(
        f"/api/v1/sessions/{s['id']}/guidance", headers=auth, json={"world_from_cam": column_major(M), "mode": "final"}
    )


def hold_until_capture(client, s, auth, M: np.ndarray, seconds=5.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        out = guide(client, s, auth, M).json
        if out["capture"]:
            return out
        time.sleep(0.05)
    return out


def assert_json_error(r, status, code=None, mentions=None):
    assert r.status_code == status, (r.status_code, r.get_data(as_text=True)[:300])
    body = r.get_json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert "Traceback" not in body["error"]["message"]
    if code:
        assert body["error"]["code"] == code, body
    if mentions:
        assert mentions in body["error"]["message"], body["error"]["message"]
    return body


# ---------------------------------------------------------------- guidance target


def test_keep_photo_guides_back_to_the_kept_photo_not_to_best(app, client):
    s, auth = new_session(client)
    start = cell_matrix(s, 0)
    best, kept = shifted(start, dx=0.5), shifted(start, dx=-0.3)
    finish_job(app, s, keep_result(column_major(best), column_major(kept)))
    r = guide(client, s, auth, start)
    assert r.status_code == 200, r.json
    out = r.json
    assert out["mode"] == "final" and out["target"] == "photo"
    assert out["position_error_m"] == pytest.approx(0.3, abs=0.01)  # toward the photo, 0.5 m would be best
    assert out["steps"][0]["action"] == "move_left"  # the photo is to the left; best is to the right
    t0, seen = time.monotonic(), []
    while time.monotonic() - t0 < 3:  # standing at best: the coach (which smooths the pose) never says capture
        seen.append(guide(client, s, auth, best).json)
        time.sleep(0.05)
    assert not any(o["capture"] or o["aligned"] for o in seen)
    assert seen[-1]["position_error_m"] == pytest.approx(0.8, abs=0.02)
    done = hold_until_capture(client, s, auth, kept)
    assert done["capture"] and done["aligned"] and done["target"] == "photo"


def test_move_decision_guides_to_the_target(app, client):
    s, auth = new_session(client)
    start = cell_matrix(s, 0)
    best = shifted(start, dy=0.25)
    doc = {
        "format": "vantage.result/1",
        "decision": "move",
        "best": best_entry(column_major(best)),
        "target": {"kind": "move", **pose_entry(column_major(best))},
        "best_captured": pose_entry(column_major(start), "images/view0000.jpg", 0),
        "why": "The move frames it.",
    }
    finish_job(app, s, doc)
    out = guide(client, s, auth, start).json
    assert out["target"] == "best" and out["position_error_m"] == pytest.approx(0.25, abs=0.01)
    assert hold_until_capture(client, s, auth, best)["capture"]


def test_old_result_without_target_still_guides_to_best(app, client):
    s, auth = new_session(client)
    start = cell_matrix(s, 0)
    best = shifted(start, dx=0.4)
    finish_job(
        app,
        s,
        {
            "format": "vantage.result/1",
            "best": {"overall": 0.5, "rating": 6, "ar_world_from_cam": column_major(best)},
            "top": [],
            "candidates": [],
        },
    )
    out = guide(client, s, auth, start).json
    assert out["target"] == "best" and out["position_error_m"] == pytest.approx(0.4, abs=0.01)
    assert out["steps"][0]["action"] == "move_right"
    rec = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).json["recommendation"]
    assert rec["decision"] == "move" and rec["keep"] is None
    assert rec["target"]["kind"] == "move" and rec["target"]["ar_world_from_cam"] == pytest.approx(column_major(best))
    conforms(rec, "Recommendation")


def test_target_outside_the_ar_frame_is_no_guidance(app, client):
    s, auth = new_session(client)
    start = cell_matrix(s, 0)
    doc = keep_result(column_major(shifted(start, dx=0.5)), None)  # a scene not in the phone's frame
    doc["target"].pop("ar_world_from_cam", None)
    finish_job(app, s, doc)
    assert_json_error(guide(client, s, auth, start), 409, "no_recommendation")


# ---------------------------------------------------------------- the session summary


def test_session_summary_exposes_decision_keep_and_target(app, client):
    s, auth = new_session(client)
    start = cell_matrix(s, 0)
    kept = column_major(shifted(start, dx=-0.3))
    doc = keep_result(column_major(shifted(start, dx=0.5)), kept)
    finish_job(app, s, doc)
    r = client.get(f"/api/v1/sessions/{s['id']}", headers=auth)
    assert r.status_code == 200
    rec = r.json["recommendation"]
    assert rec["decision"] == "keep_photo"
    assert rec["keep"]["name"] == "images/view0003.jpg" and rec["keep"]["index"] == 3
    assert rec["keep"]["viewpoint"] == {"mean": 0.607, "spread": 0.003}
    assert rec["target"]["kind"] == "photo" and rec["target"]["name"] == "images/view0003.jpg"
    assert rec["target"]["ar_world_from_cam"] == pytest.approx(kept)
    assert rec["best_captured"]["name"] == "images/view0003.jpg"
    assert rec["why"] == doc["why"] and rec["subject"]["source"] == "rays"
    assert rec["best"]["gain"] == {"mean": 0.004, "sigma": 0.006}
    assert rec["best"]["viewpoint"]["mean"] == 0.61 and rec["best"]["subject"]["cuts"] is False
    assert rec["candidates"] == 300 and len(json.dumps(rec)) < 6000  # no candidate lists in the summary
    conforms(rec, "Recommendation")
    full = client.get(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).json
    assert full["decision"] == "keep_photo" and full["target"]["name"] == "images/view0003.jpg"
    conforms(full, "Result")


def test_dashboard_script_knows_the_decision(client):
    js = client.get("/static/dashboard.js").get_data(as_text=True)
    assert "is already the best view found" in js and "best move:" in js
    assert b'id="decision-line"' in client.get("/").data


# ---------------------------------------------------------------- bad results


@pytest.mark.parametrize(
    "bad_ar",
    [
        [1, 2, 3],
        [0] * 16,
        ["a"] * 16,
        "nope",
        {"m": 1},
        [True] * 16,
        [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 1e9, 0, 0, 1],
    ],
)
def test_malformed_target_is_a_clear_json_error(app, client, bad_ar):
    s, auth = new_session(client)
    start = cell_matrix(s, 0)
    finish_job(app, s, keep_result(column_major(shifted(start, dx=0.5)), bad_ar))
    body = assert_json_error(guide(client, s, auth, start), 409, "bad_target", mentions="target.ar_world_from_cam")
    assert "images/view0003.jpg" in body["error"]["message"]  # it names the photo it cannot guide to
    state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth)
    assert state.status_code == 200 and state.json["recommendation"]["decision"] == "keep_photo"


def test_non_finite_target_is_a_clear_json_error(app, client):
    s, auth = new_session(client)
    start = cell_matrix(s, 0)
    doc = keep_result(column_major(shifted(start, dx=0.5)), [float("nan")] * 16)
    finish_job(app, s, json.dumps(doc))  # NaN, as Python's json writes it
    assert_json_error(guide(client, s, auth, start), 409, "bad_target")


def test_malformed_target_of_a_move_falls_back_to_best(app, client):
    s, auth = new_session(client)
    start = cell_matrix(s, 0)
    best = shifted(start, dx=0.2)
    finish_job(
        app,
        s,
        {
            "format": "vantage.result/1",
            "decision": "move",
            "best": best_entry(column_major(best)),
            "target": {"kind": "move", "ar_world_from_cam": [1, 2]},
        },
    )
    out = guide(client, s, auth, start)
    assert out.status_code == 200 and out.json["target"] == "best"
    assert out.json["position_error_m"] == pytest.approx(0.2, abs=0.01)


@pytest.mark.parametrize(
    "doc",
    [
        {"format": "vantage.result/1", "best": [1, 2], "target": "photo", "decision": 7, "keep": "x", "why": 3},
        {"format": "vantage.result/1", "decision": "keep_photo", "best": {}, "target": None, "top": "none"},
        "[1, 2, 3]",
        "{not json",
    ],
)
def test_garbage_results_never_give_a_500(app, client, doc):
    s, auth = new_session(client)
    finish_job(app, s, doc)
    state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth)
    assert state.status_code == 200
    rec = state.json["recommendation"]
    if rec is not None:
        assert rec["decision"] == "move" or rec["decision"] == "keep_photo"
        conforms(rec, "Recommendation")
    assert_json_error(guide(client, s, auth, cell_matrix(s, 0)), 409, "no_recommendation")
