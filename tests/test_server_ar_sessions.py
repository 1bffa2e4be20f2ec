"""AR sessions and relocalization through the API (Flask test client, real SQLite, the real localizer process):
a second AR session's poses are refused until it is registered, then converted into the first session's frame."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from guidance.frames import column_major_from_matrix, matrix_from_column_major, projection_from_K
from server.app import create_app
from server.app.simphone import multipart
from server.pipeline.synthetic import default_K, make_world

sys.path.insert(0, str(Path(__file__).resolve().parent / "client"))
from scene_helper import cam_from_synthetic  # noqa: E402  (the e2e test's camera: AR pose -> synthetic render)

W, H = 320, 240
K = default_K(W, H)
PROJ = projection_from_K(K, W, H)


@pytest.fixture
def client(tmp_path):
    app = create_app({"DATA_DIR": tmp_path / "data"})
    yield app.test_client()
    app.extensions["vantage"].close()


def _pose(x, y, z, yaw_deg=0.0):
    """A phone pose (GL world_from_cam, 16 column-major) at (x, y, z) turned yaw_deg left."""
    a = math.radians(yaw_deg)
    M = np.eye(4)
    M[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    M[:3, 3] = [x, y, z]
    return column_major_from_matrix(M)


def _photo(world_from_cam_scene16) -> bytes:
    rgb = make_world(0).render(K, cam_from_synthetic(world_from_cam_scene16), W, H, supersample=2)[0]
    return cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()


def _meta(pose16, ar_session, **extra):
    return {"world_from_cam": pose16, "projection": PROJ, "width": W, "height": H, "ar_session": ar_session, **extra}


def _session(client):
    r = client.post("/api/v1/sessions", json={"subject_distance_m": 3.5, "side_m": 0.8, "width_px": 1050})
    assert r.status_code == 201, r.json
    s = r.json
    return s, {"Authorization": f"Bearer {s['token']}"}, f"/api/v1/sessions/{s['id']}"


def _scene_to(truth, pose16):
    return column_major_from_matrix(truth @ matrix_from_column_major(pose16))


def _ar_from_scene(truth, scene16):
    return column_major_from_matrix(np.linalg.inv(truth) @ matrix_from_column_major(scene16))


def test_a_new_ar_session_is_relocalized_and_its_poses_converted(client):
    s, auth, base = _session(client)
    r = client.post(f"{base}/ar-sessions", json={"ar_session": "first"}, headers=auth)
    assert r.status_code == 201 and r.json["registered"] and r.json["method"] == "origin"
    cells = [c["ar_world_from_cam"] for c in s["plan"]["cells"]]
    for cell in cells:
        up = client.post(f"{base}/views", headers=auth, data=multipart(_photo(cell), _meta(cell, "first")))
        assert up.status_code == 201, up.json
    # a new AR session: its origin is where the phone stands now, 0.75 m aside and turned 15 degrees
    truth = matrix_from_column_major(_pose(0.7, 0.05, 0.3, 15.0))  # scene_from_ar of the new session
    r = client.post(f"{base}/ar-sessions", json={"ar_session": "second"}, headers=auth)
    assert r.status_code == 201 and not r.json["registered"] and r.json["relocalize"]["possible"]
    here = _ar_from_scene(truth, cells[4])
    g = client.post(f"{base}/guidance", json={"world_from_cam": here, "ar_session": "second"}, headers=auth)
    assert g.status_code == 409 and g.json["error"]["code"] == "ar_session_unregistered"
    v = client.post(f"{base}/views", headers=auth, data=multipart(_photo(cells[4]), _meta(here, "second")))
    assert v.status_code == 409 and v.json["error"]["code"] == "ar_session_unregistered"
    assert client.get(base, headers=auth).json["view_count"] == len(cells), (
        "nothing stored from the unregistered session"
    )
    # relocalization photos from two spots near the grid's middle, in the new session's world
    spots = [_pose(0.1, 0.0, 0.2, -6.0), _pose(-0.15, 0.05, 0.15, 4.0)]
    result = None
    for scene16 in spots:
        ar16 = _ar_from_scene(truth, scene16)
        result = client.post(
            f"{base}/ar-sessions/second/photos", headers=auth, data=multipart(_photo(scene16), _meta(ar16, "second"))
        )
        assert result.status_code == 200, result.json
        assert result.json["photo"]["success"], result.json
    assert result.json["registered"] and result.json["method"] == "relocalized", result.json
    est = np.asarray(result.json["scene_from_ar"])
    assert np.linalg.norm(est[:3, 3] - truth[:3, 3]) < 0.03
    assert 0 <= result.json["registration_error_m"] <= 0.015  # (two photos further apart would have asked for a third)
    assert math.degrees(math.acos(min(1, (np.trace(est[:3, :3].T @ truth[:3, :3]) - 1) / 2))) < 1.0
    # from now on the new session's poses are converted into the scene frame
    v = client.post(
        f"{base}/views",
        headers=auth,
        data=multipart(_photo(cells[0]), _meta(_ar_from_scene(truth, cells[0]), "second")),
    )
    assert v.status_code == 201, v.json
    stored = matrix_from_column_major(v.json["view"]["world_from_cam"])
    assert np.linalg.norm(stored[:3, 3] - matrix_from_column_major(cells[0])[:3, 3]) < 0.03
    assert v.json["view"]["ar_session"] == "second"
    g = client.post(
        f"{base}/guidance",
        json={"world_from_cam": _ar_from_scene(truth, cells[0]), "ar_session": "second"},
        headers=auth,
    )
    assert g.status_code == 200 and g.json["position_error_m"] < 1.0
    # an unlabelled pose could be from either world now
    g = client.post(f"{base}/guidance", json={"world_from_cam": cells[0]}, headers=auth)
    assert g.status_code == 400 and "ar_session" in g.json["error"]["message"]


def test_before_three_views_the_plan_is_reanchored_explicitly(client):
    s, auth, base = _session(client)
    client.post(f"{base}/ar-sessions", json={"ar_session": "a"}, headers=auth)
    cell = s["plan"]["cells"][0]["ar_world_from_cam"]
    assert client.post(f"{base}/views", headers=auth, data=multipart(_photo(cell), _meta(cell, "a"))).status_code == 201
    r = client.post(f"{base}/ar-sessions", json={"ar_session": "b"}, headers=auth)
    assert not r.json["registered"] and not r.json["relocalize"]["possible"]
    assert r.json["relocalize"]["first_view"]["world_from_cam"] == cell
    p = client.post(
        f"{base}/ar-sessions/b/photos", headers=auth, data=multipart(_photo(cell), _meta(_pose(0, 0, 0), "b"))
    )
    assert p.status_code == 409 and p.json["error"]["code"] == "relocalization_unavailable"
    # standing where the first photo was taken: that pose is the first photo's pose
    here = _pose(0.4, 0.0, 0.1, 20.0)
    r = client.post(f"{base}/ar-sessions/b/reanchor", json={"how": "first_photo", "world_from_cam": here}, headers=auth)
    assert r.status_code == 200 and r.json["registered"] and r.json["method"] == "first_photo"
    g = client.post(f"{base}/guidance", json={"world_from_cam": here, "ar_session": "b"}, headers=auth)
    assert g.status_code == 200
    # or starting the grid again: the one photo goes, the plan is anchored here, the old session no longer counts
    r = client.post(f"{base}/ar-sessions", json={"ar_session": "c"}, headers=auth)
    assert not r.json["registered"]
    r = client.post(f"{base}/ar-sessions/c/reanchor", json={"how": "restart", "world_from_cam": here}, headers=auth)
    assert r.status_code == 200 and r.json["registered"] and r.json["coverage"]["done"] == []
    state = client.get(base, headers=auth).json
    assert state["view_count"] == 0
    g = client.post(f"{base}/guidance", json={"world_from_cam": here, "ar_session": "a"}, headers=auth)
    assert g.status_code == 409 and g.json["error"]["code"] == "ar_session_unregistered"
    bad = client.post(f"{base}/ar-sessions/c/reanchor", json={"how": "somewhere", "world_from_cam": here}, headers=auth)
    assert bad.status_code == 400
    assert client.post(f"{base}/ar-sessions", json={"ar_session": ""}, headers=auth).status_code == 400
    assert client.get(f"{base}/ar-sessions/nope", headers=auth).status_code == 404


def test_a_relocalized_session_captures_closer_to_its_cell(client):
    """A registered (not the first) AR session carries the registration's error: its photos are taken only within
    ``REGISTRATION_ALLOWANCE_M`` less of the cell, so they still land within the tolerance in the scene frame."""
    import time

    from server.app.guidance_api import REGISTRATION_ALLOWANCE_M

    s, auth, base = _session(client)
    client.post(f"{base}/ar-sessions", json={"ar_session": "a"}, headers=auth)
    cell0 = s["plan"]["cells"][0]["ar_world_from_cam"]
    assert (
        client.post(f"{base}/views", headers=auth, data=multipart(_photo(cell0), _meta(cell0, "a"))).status_code == 201
    )
    client.post(f"{base}/ar-sessions", json={"ar_session": "b"}, headers=auth)
    here = _pose(0.4, 0.0, 0.1, 20.0)
    r = client.post(f"{base}/ar-sessions/b/reanchor", json={"how": "first_photo", "world_from_cam": here}, headers=auth)
    assert r.json["registered"]
    scene_from_b = matrix_from_column_major(cell0) @ np.linalg.inv(matrix_from_column_major(here))
    # 3.8 cm to the right of the next cell: inside 0.85 x 5 cm, outside that less the 1 cm allowance
    off = matrix_from_column_major(s["plan"]["cells"][1]["ar_world_from_cam"])
    off[:3, 3] += off[:3, 0] * 0.038
    assert 0.85 * 0.05 - REGISTRATION_ALLOWANCE_M < 0.038 < 0.85 * 0.05

    def held(ar_session, pose, seconds=1.5):
        answers = []
        t_end = time.time() + seconds
        while time.time() < t_end:
            g = client.post(
                f"{base}/guidance",
                json={"world_from_cam": column_major_from_matrix(pose), "ar_session": ar_session},
                headers=auth,
            )
            assert g.status_code == 200, g.json
            answers.append(g.json)
            time.sleep(0.05)
        return answers

    from_b = held("b", np.linalg.inv(scene_from_b) @ off)
    assert all(abs(a["position_error_m"] - 0.038) < 0.005 for a in from_b[5:])  # the same place in the scene frame
    assert not any(a["capture"] for a in from_b)
    from_a = held("a", off)
    assert any(a["capture"] for a in from_a)


def test_the_capture_margin_grows_with_the_registrations_expected_error():
    """The first AR session needs no margin; a registered one at least REGISTRATION_ALLOWANCE_M, more when its
    relocalization photos were less sure (a multiple of their expected error, stored with the registration)."""
    from server.app.core import LiveSession
    from server.app.guidance_api import REGISTRATION_ALLOWANCE_M, REGISTRATION_COVERAGE, registration_allowance

    shifted = np.eye(4)
    shifted[:3, 3] = [0.5, 0.0, 0.2]
    live = LiveSession(
        "s",
        "t",
        ar_frames={"first": np.eye(4), "tight": shifted, "loose": shifted, "by_eye": shifted},
        ar_frame_errors={"tight": 0.002, "loose": 0.018},
    )
    assert registration_allowance(live, None) == 0.0 and registration_allowance(live, "first") == 0.0
    assert registration_allowance(live, "tight") == REGISTRATION_ALLOWANCE_M
    assert registration_allowance(live, "by_eye") == REGISTRATION_ALLOWANCE_M
    assert registration_allowance(live, "loose") == pytest.approx(REGISTRATION_COVERAGE * 0.018)
