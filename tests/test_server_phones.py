"""One phone guides a session at a time (Flask test client): a second phone is refused until it takes over, and
then gets its own, fresh guidance state."""

from server.app import create_app


def _setup(tmp_path):
    app = create_app({"DATA_DIR": tmp_path / "data"})
    client = app.test_client()
    s = client.post("/api/v1/sessions", json={"n_views": 4}).json
    return app, client, s, {"Authorization": f"Bearer {s['token']}"}, f"/api/v1/sessions/{s['id']}"


def test_a_second_phone_is_told_and_may_take_over(tmp_path):
    app, client, s, auth, base = _setup(tmp_path)
    try:
        cell = s["plan"]["cells"][0]["ar_world_from_cam"]
        assert client.post(f"{base}/phone", json={"phone": "A"}, headers=auth).status_code == 200
        g = client.post(f"{base}/guidance", json={"world_from_cam": cell, "phone": "A"}, headers=auth)
        assert g.status_code == 200
        b = client.post(f"{base}/phone", json={"phone": "B"}, headers=auth)
        assert b.status_code == 409 and b.json["error"]["code"] == "another_phone_active"
        g = client.post(f"{base}/guidance", json={"world_from_cam": cell, "phone": "B"}, headers=auth)
        assert g.status_code == 409 and g.json["error"]["code"] == "another_phone_active"
        live = app.extensions["vantage"].live(s["id"])
        coach_a = live.coach
        assert coach_a is not None
        b = client.post(f"{base}/phone", json={"phone": "B", "take_over": True}, headers=auth)
        assert b.status_code == 200 and b.json["active"]
        assert live.coach is None, "the new phone starts with fresh guidance state"
        assert (
            client.post(f"{base}/guidance", json={"world_from_cam": cell, "phone": "B"}, headers=auth).status_code
            == 200
        )
        assert live.coach is not coach_a
        g = client.post(f"{base}/guidance", json={"world_from_cam": cell, "phone": "A"}, headers=auth)
        assert g.status_code == 409, "the phone that was taken over from is told so"
        assert client.post(f"{base}/phone", json={"phone": ""}, headers=auth).status_code == 400
        assert client.post(f"{base}/phone", json={"phone": "C", "take_over": "yes"}, headers=auth).status_code == 400
    finally:
        app.extensions["vantage"].close()
