"""API tests with Flask's test client: every route and every error of issue 8 (real SQLite, real files)."""

from __future__ import annotations

import io
import json
import time

import cv2
import numpy as np
import pytest
from PIL import Image

from server.app import create_app
from server.app.simphone import jpeg_bytes, multipart, png_bytes, noise_image

PROJ = [1.5, 0, 0, 0, 0, 2.0, 0, 0, 0, 0, -1.0002, -1, 0, 0, -0.020002, 0]


@pytest.fixture
def app(tmp_path):
    app = create_app({"DATA_DIR": tmp_path / "data"})
    yield app
    app.extensions["vantage"].close()


@pytest.fixture
def client(app):
    return app.test_client()


def new_session(client, **body):
    r = client.post("/api/v1/sessions", json=body or {"n_views": 4})
    assert r.status_code == 201, r.json
    return r.json


def auth(session):
    return {"Authorization": f"Bearer {session['token']}"}


def cell_pose(session, index=0):
    return session["plan"]["cells"][index]["ar_world_from_cam"]


def meta_for(session, index=0, **extra):
    meta = {
        "world_from_cam": cell_pose(session, index),
        "projection": PROJ,
        "width": 64,
        "height": 48,
        "timestamp": 1.5,
    }
    meta.update(extra)
    return meta


def upload(client, session, image=None, meta=None, route="views"):
    image = image if image is not None else jpeg_bytes(noise_image())
    meta = meta if meta is not None else meta_for(session)
    return client.post(f"/api/v1/sessions/{session['id']}/{route}", headers=auth(session), data=multipart(image, meta))


def assert_error(response, status, code=None, mentions=None):
    assert response.status_code == status, (response.status_code, response.get_data(as_text=True)[:300])
    body = response.get_json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    if code:
        assert body["error"]["code"] == code
    if mentions:
        assert mentions in body["error"]["message"], body["error"]["message"]
    return body


# ---------------------------------------------------------------- sessions and auth


def test_create_session_returns_token_pairing_url_and_plan(client):
    s = new_session(client, subject_distance_m=1.5, side_m=1.0, n_views=6)
    assert len(s["id"]) == 32 and len(s["token"]) >= 43  # 32 random bytes, url-safe base64
    assert s["pair_url"].startswith("http://localhost/client/?session=" + s["id"])
    assert s["pair_url"].endswith("#token=" + s["token"])  # the fragment never reaches a server log
    assert s["plan"]["format"] == "vantage.plan/1" and len(s["plan"]["cells"]) >= 6
    state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth(s))
    assert state.status_code == 200
    doc = state.json
    assert doc["view_count"] == 0 and doc["views"] == [] and doc["job"] is None and doc["recommendation"] is None
    assert doc["coverage"] == {"done": [], "total": len(s["plan"]["cells"]), "next": 0}
    assert doc["pair_url"] == s["pair_url"]


def test_create_session_from_a_start_pose_anchors_the_plan(client):
    start = np.eye(4)
    start[:3, 3] = [1.0, 1.4, -2.0]
    s = new_session(client, start_world_from_cam=start.T.ravel().tolist(), n_views=4)
    centers = np.array([np.asarray(c["world_from_cam"])[:3, 3] for c in s["plan"]["cells"]])
    assert np.allclose(centers.mean(axis=0), start[:3, 3], atol=1e-6)


@pytest.mark.parametrize(
    "body, field",
    [
        ({"subject_distance_m": -1}, "subject_distance_m"),
        ({"side_m": "wide"}, "side_m"),
        ({"n_views": 1000}, "n_views"),
        ({"width_px": 3.5}, "width_px"),
        ({"start_world_from_cam": [1, 2, 3]}, "start_world_from_cam"),
    ],
)
def test_create_session_rejects_bad_options(client, body, field):
    assert_error(client.post("/api/v1/sessions", json=body), 400, mentions=field)


def test_create_session_rejects_a_body_that_is_not_an_object(client):
    assert_error(client.post("/api/v1/sessions", data="[1, 2]", content_type="application/json"), 400)
    assert_error(client.post("/api/v1/sessions", data="{nope", content_type="application/json"), 400)


def test_routes_need_the_bearer_token(client):
    s = new_session(client)
    sid = s["id"]
    body = assert_error(client.get(f"/api/v1/sessions/{sid}"), 401, "unauthorized")
    assert "Bearer" in body["error"]["message"]
    r = client.get(f"/api/v1/sessions/{sid}", headers={"Authorization": "Basic abc"})
    assert_error(r, 401)
    assert r.headers["WWW-Authenticate"].startswith("Bearer")
    for method, path in [
        ("get", "/pair.svg"),
        ("get", "/pair.png"),
        ("post", "/views"),
        ("post", "/final"),
        ("post", "/recommendation"),
        ("get", "/recommendation"),
        ("post", "/guidance"),
        ("post", "/plan"),
        ("delete", ""),
        ("get", "/recommendation/best.png"),
    ]:
        assert_error(getattr(client, method)(f"/api/v1/sessions/{sid}{path}"), 401)


def test_another_sessions_token_is_a_404(client):
    a, b = new_session(client), new_session(client)
    assert_error(client.get(f"/api/v1/sessions/{a['id']}", headers=auth(b)), 404, "not_found")
    assert_error(upload(client, {**a, "token": b["token"]}), 404)
    assert_error(client.get(f"/api/v1/sessions/{a['id']}", headers={"Authorization": "Bearer " + "x" * 43}), 404)
    assert_error(client.get("/api/v1/sessions/../../etc/passwd", headers=auth(a)), 404)
    assert_error(client.get("/api/v1/sessions/not-an-id", headers=auth(a)), 404)
    # b's views stay b's: a view id of b is not found through a
    view_id = upload(client, b).json["id"]
    assert_error(client.get(f"/api/v1/sessions/{a['id']}/views/{view_id}/image", headers=auth(a)), 404)
    assert client.get(f"/api/v1/sessions/{b['id']}/views/{view_id}/image", headers=auth(b)).status_code == 200


def test_pairing_qr_codes_carry_the_pairing_url(client):
    s = new_session(client)
    svg = client.get(f"/api/v1/sessions/{s['id']}/pair.svg", headers=auth(s))
    assert svg.status_code == 200 and svg.mimetype == "image/svg+xml" and b"<svg" in svg.data
    png = client.get(f"/api/v1/sessions/{s['id']}/pair.png", headers=auth(s))
    assert png.status_code == 200 and png.mimetype == "image/png"
    gray = np.asarray(Image.open(io.BytesIO(png.data)).convert("L"))
    decoded = {cv2.QRCodeDetector().detectAndDecode(gray)[0], cv2.QRCodeDetectorAruco().detectAndDecode(gray)[0]}
    assert s["pair_url"] in decoded


def test_plan_can_be_reanchored_at_the_phone_pose(client):
    s = new_session(client)
    start = np.eye(4)
    start[:3, 3] = [0.0, 1.5, 0.0]
    r = client.post(
        f"/api/v1/sessions/{s['id']}/plan",
        headers=auth(s),
        json={"world_from_cam": start.T.ravel().tolist(), "n_views": 6},
    )
    assert r.status_code == 200
    assert len(r.json["plan"]["cells"]) >= 6 and r.json["coverage"]["next"] == 0
    state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth(s)).json
    assert state["plan"] == r.json["plan"]
    assert_error(
        client.post(f"/api/v1/sessions/{s['id']}/plan", headers=auth(s), json={}), 400, mentions="world_from_cam"
    )


def test_delete_session_removes_it(client, app):
    s = new_session(client)
    upload(client, s)
    folder = app.extensions["vantage"].storage.session_dir(s["id"])
    assert folder.exists()
    assert client.delete(f"/api/v1/sessions/{s['id']}", headers=auth(s)).status_code == 200
    assert not folder.exists()
    assert_error(client.get(f"/api/v1/sessions/{s['id']}", headers=auth(s)), 404)


# ---------------------------------------------------------------- views


def test_upload_view_stores_image_pose_and_updates_coverage(client):
    s = new_session(client)
    image = jpeg_bytes(noise_image(64, 48, seed=3))
    r = upload(client, s, image, meta_for(s, 0))
    assert r.status_code == 201
    body = r.json
    assert body["duplicate"] is False and body["view_count"] == 1
    assert body["coverage"]["done"] == [0] and body["coverage"]["next"] == 1
    view = body["view"]
    assert view["bytes"] == len(image) and (view["width"], view["height"]) == (64, 48)
    assert view["world_from_cam"] == pytest.approx(cell_pose(s, 0))
    got = client.get(view["image_url"], headers=auth(s))
    assert got.status_code == 200 and got.data == image and got.mimetype == "image/jpeg"
    thumb = client.get(view["thumb_url"], headers=auth(s))
    assert thumb.status_code == 200 and Image.open(io.BytesIO(thumb.data)).format == "JPEG"
    png = png_bytes(noise_image(64, 48, seed=4))
    r = upload(client, s, png, meta_for(s, 1, K=[[50, 0, 32], [0, 50, 24], [0, 0, 1]], projection=None))
    assert r.status_code == 201 and r.json["coverage"]["done"] == [0, 1]
    assert client.get(r.json["view"]["image_url"], headers=auth(s)).data == png


def test_retried_upload_with_the_same_key_is_stored_once(client):
    s = new_session(client)
    meta = meta_for(s, idempotency_key="phone-upload-1")
    first = upload(client, s, meta=meta)
    again = upload(client, s, meta=meta)
    assert first.status_code == 201 and again.status_code == 200
    assert again.json["duplicate"] is True and again.json["id"] == first.json["id"]
    assert client.get(f"/api/v1/sessions/{s['id']}", headers=auth(s)).json["view_count"] == 1
    other = upload(client, s, meta=meta_for(s, idempotency_key="phone-upload-2"))
    assert other.status_code == 201 and other.json["view_count"] == 2


def test_unposed_views_are_accepted(client):
    s = new_session(client)
    r = upload(client, s, meta={"width": 64, "height": 48})
    assert r.status_code == 201 and r.json["view"]["world_from_cam"] is None
    assert r.json["coverage"]["done"] == []


def test_delete_view(client):
    s = new_session(client)
    view = upload(client, s).json["view"]
    r = client.delete(f"/api/v1/sessions/{s['id']}/views/{view['id']}", headers=auth(s))
    assert r.status_code == 200 and r.json["view_count"] == 0 and r.json["coverage"]["done"] == []
    assert_error(client.delete(f"/api/v1/sessions/{s['id']}/views/{view['id']}", headers=auth(s)), 404)
    assert_error(client.get(view["image_url"], headers=auth(s)), 404)
    assert_error(client.delete(f"/api/v1/sessions/{s['id']}/views/zzz", headers=auth(s)), 404)


def _scaled(pose16, factor):
    M = np.asarray(pose16, dtype=float).reshape(4, 4).T.copy()
    M[:3, :3] *= factor
    return M.T.ravel().tolist()


@pytest.mark.parametrize(
    "change, field",
    [
        ({"world_from_cam": [1.0] * 15}, "world_from_cam"),
        ({"world_from_cam": [float("nan")] + [0.0] * 15}, "world_from_cam"),
        ({"world_from_cam": "identity"}, "world_from_cam"),
        ("scale", "world_from_cam"),
        ("transposed", "world_from_cam"),
        ({"width": 0}, "width"),
        ({"height": -4}, "height"),
        ({"width": 64.5}, "width"),
        ({"width": True}, "width"),
        ({"projection": None}, "projection"),
        ({"projection": [0.0] * 16}, "projection"),
        ({"K": [[1, 0], [0, 1]], "projection": None}, "K"),
        ({"K": [[-5, 0, 1], [0, 5, 1], [0, 0, 1]], "projection": None}, "K"),
        ({"timestamp": "yesterday"}, "timestamp"),
        ({"idempotency_key": "k" * 500}, "idempotency_key"),
    ],
)
def test_bad_metadata_is_a_400_naming_the_field(client, change, field):
    s = new_session(client)
    meta = meta_for(s)
    if change == "scale":
        meta["world_from_cam"] = _scaled(meta["world_from_cam"], 1.01)
    elif change == "transposed":  # row-major with a translation: last row is not 0 0 0 1
        M = np.asarray(meta["world_from_cam"]).reshape(4, 4).T.copy()
        M[:3, 3] = [0.5, 0.2, 0.1]
        meta["world_from_cam"] = M.ravel().tolist()
    else:
        meta.update(change)
        meta = {k: v for k, v in meta.items() if v is not None}
    assert_error(upload(client, s, meta=meta), 400, mentions=field)
    assert client.get(f"/api/v1/sessions/{s['id']}", headers=auth(s)).json["view_count"] == 0


def test_rotation_within_tolerance_is_accepted(client):
    s = new_session(client)
    meta = meta_for(s)
    meta["world_from_cam"] = _scaled(meta["world_from_cam"], 1.0004)  # orthonormal to 1e-3
    assert upload(client, s, meta=meta).status_code == 201


def test_bad_multipart_and_meta(client):
    s = new_session(client)
    url = f"/api/v1/sessions/{s['id']}/views"
    assert_error(client.post(url, headers=auth(s), json={"image": "x"}), 415)
    assert_error(
        client.post(url, headers=auth(s), data={"meta": json.dumps(meta_for(s))}, content_type="multipart/form-data"),
        400,
        mentions="image",
    )
    assert_error(
        client.post(url, headers=auth(s), data={"image": (io.BytesIO(jpeg_bytes(noise_image())), "a.jpg")}),
        400,
        mentions="meta",
    )
    assert_error(
        client.post(
            url, headers=auth(s), data={"image": (io.BytesIO(jpeg_bytes(noise_image())), "a.jpg"), "meta": "{not json"}
        ),
        400,
        mentions="meta",
    )
    assert_error(
        client.post(
            url, headers=auth(s), data={"image": (io.BytesIO(jpeg_bytes(noise_image())), "a.jpg"), "meta": "[1, 2]"}
        ),
        400,
        mentions="meta",
    )


def test_images_are_validated_by_decoding(client):
    s = new_session(client)
    good = jpeg_bytes(noise_image(64, 48))
    gif = io.BytesIO()
    Image.fromarray(noise_image(64, 48)).save(gif, "GIF")
    for data in (b"", b"not an image at all", good[: len(good) // 2], gif.getvalue(), b"\x89PNG\r\n\x1a\n" + b"0" * 64):
        assert_error(upload(client, s, image=data), 400, "invalid_image", mentions="image")
    assert client.get(f"/api/v1/sessions/{s['id']}", headers=auth(s)).json["view_count"] == 0


def test_limits(tmp_path):
    app = create_app({"DATA_DIR": tmp_path / "d", "MAX_IMAGE_BYTES": 20_000, "MAX_VIEWS": 3, "MAX_PIXELS": 100 * 100})
    try:
        client = app.test_client()
        s = new_session(client)
        big = png_bytes(noise_image(90, 90))  # noise does not compress: > 20 kB
        assert len(big) > 20_000
        assert_error(upload(client, s, image=big), 413, "too_large")
        huge = client.post(
            f"/api/v1/sessions/{s['id']}/views",
            headers=auth(s),
            data={"image": (io.BytesIO(b"0" * 2_000_000), "a.jpg"), "meta": "{}"},
        )
        assert_error(huge, 413)
        many_pixels = jpeg_bytes(np.zeros((120, 120, 3), np.uint8))
        assert_error(upload(client, s, image=many_pixels), 400, mentions="pixels")
        for i in range(3):
            assert upload(client, s, meta=meta_for(s, i)).status_code == 201
        assert_error(upload(client, s, meta=meta_for(s, 3)), 413, mentions="limit")
        assert_error(upload(client, s, image=big, route="final"), 413)
    finally:
        app.extensions["vantage"].close()


def test_final_photo(client):
    s = new_session(client)
    assert_error(client.get(f"/api/v1/sessions/{s['id']}/final/image", headers=auth(s)), 404)
    first = jpeg_bytes(noise_image(64, 48, seed=7))
    r = upload(client, s, first, route="final")
    assert r.status_code == 201 and r.json["final"]["bytes"] == len(first)
    second = jpeg_bytes(noise_image(64, 48, seed=8))
    assert upload(client, s, second, route="final").status_code == 201
    got = client.get(f"/api/v1/sessions/{s['id']}/final/image", headers=auth(s))
    assert got.status_code == 200 and got.data == second
    state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth(s)).json
    assert state["final"]["bytes"] == len(second) and state["view_count"] == 0
    assert_error(upload(client, s, b"junk", route="final"), 400)


# ---------------------------------------------------------------- jobs (routes; the pipeline itself in
# test_server_jobs)


def test_recommendation_routes_before_any_result(client):
    s = new_session(client)
    base = f"/api/v1/sessions/{s['id']}"
    assert_error(client.post(base + "/recommendation", headers=auth(s)), 409, "no_views")
    assert_error(client.get(base + "/recommendation", headers=auth(s)), 404)
    for name in ("heatmap.png", "best.png", "top.png", "report.html"):
        assert_error(client.get(f"{base}/recommendation/{name}", headers=auth(s)), 404)
    assert_error(client.get(base + "/jobs/" + "0" * 32, headers=auth(s)), 404)
    assert_error(client.post(base + "/jobs/" + "0" * 32 + "/cancel", headers=auth(s)), 404)
    upload(client, s)
    assert_error(client.post(base + "/recommendation", headers=auth(s), json={"top_k": 0}), 400, mentions="top_k")
    assert_error(client.post(base + "/recommendation", headers=auth(s), json={"no_synthesis": "yes"}), 400)


# ---------------------------------------------------------------- guidance


def test_guidance_coaches_toward_the_next_cell_and_says_capture(client):
    s = new_session(client)
    url = f"/api/v1/sessions/{s['id']}/guidance"
    far = np.asarray(cell_pose(s, 0)).reshape(4, 4).T.copy()
    far[:3, 3] += [0.4, 0.0, 0.0]
    r = client.post(url, headers=auth(s), json={"world_from_cam": far.T.ravel().tolist(), "mode": "capture"})
    assert r.status_code == 200
    out = r.json
    assert out["mode"] == "capture" and out["target"] == 0 and out["aligned"] is False
    assert {"aligned", "capture", "position_error_m", "angle_error_deg", "steps", "text", "velocity"} <= set(out)
    assert out["position_error_m"] == pytest.approx(0.4, abs=0.01)
    assert out["steps"][0]["action"] == "move_left" and "left" in out["text"].lower()
    captured, t0 = None, time.monotonic()
    while time.monotonic() - t0 < 5:  # hold still at the cell until the coach says capture (hold 0.5 s)
        out = client.post(url, headers=auth(s), json={"world_from_cam": cell_pose(s, 0)}).json
        if out["capture"]:
            captured = out
            break
        time.sleep(0.05)
    assert captured is not None and captured["aligned"] and captured["steps"][0]["action"] == "capture"
    upload(client, s, meta=meta_for(s, 0))
    out = client.post(url, headers=auth(s), json={"world_from_cam": cell_pose(s, 0)}).json
    assert out["target"] == 1 and out["coverage"]["done"] == [0] and not out["capture"]


def test_guidance_when_the_plan_is_done(client):
    s = new_session(client, n_views=4)
    for i in range(len(s["plan"]["cells"])):
        assert upload(client, s, meta=meta_for(s, i)).status_code == 201
    out = client.post(
        f"/api/v1/sessions/{s['id']}/guidance", headers=auth(s), json={"world_from_cam": cell_pose(s, 0)}
    ).json
    assert out["done"] is True and out["target"] is None and out["coverage"]["next"] is None


def test_guidance_errors(client):
    s = new_session(client)
    url = f"/api/v1/sessions/{s['id']}/guidance"
    assert_error(client.post(url, headers=auth(s), json={}), 400, mentions="world_from_cam")
    assert_error(
        client.post(url, headers=auth(s), json={"world_from_cam": cell_pose(s), "mode": "sideways"}),
        400,
        mentions="mode",
    )
    assert_error(client.post(url, headers=auth(s), json={"world_from_cam": [0] * 16}), 400, mentions="world_from_cam")
    assert_error(
        client.post(url, headers=auth(s), json={"world_from_cam": cell_pose(s), "mode": "final"}),
        409,
        "no_recommendation",
    )
    assert_error(client.post(url, headers=auth(s), data="nope", content_type="application/json"), 400)


def test_guidance_is_rate_limited_per_session(tmp_path):
    app = create_app({"DATA_DIR": tmp_path / "d", "GUIDANCE_HZ": 20, "GUIDANCE_BURST": 5})
    try:
        client = app.test_client()
        a, b = new_session(client), new_session(client)
        codes = [
            client.post(
                f"/api/v1/sessions/{a['id']}/guidance", headers=auth(a), json={"world_from_cam": cell_pose(a)}
            ).status_code
            for _ in range(12)
        ]
        assert codes[:5] == [200] * 5 and 429 in codes
        r = client.post(f"/api/v1/sessions/{a['id']}/guidance", headers=auth(a), json={"world_from_cam": cell_pose(a)})
        assert_error(r, 429, "rate_limited")
        assert int(r.headers["Retry-After"]) >= 1
        # another session has its own budget
        assert (
            client.post(
                f"/api/v1/sessions/{b['id']}/guidance", headers=auth(b), json={"world_from_cam": cell_pose(b)}
            ).status_code
            == 200
        )
        time.sleep(0.3)  # 20 Hz refills 6 requests in 0.3 s
        assert (
            client.post(
                f"/api/v1/sessions/{a['id']}/guidance", headers=auth(a), json={"world_from_cam": cell_pose(a)}
            ).status_code
            == 200
        )
    finally:
        app.extensions["vantage"].close()


def test_default_rate_allows_30_hz_phones(client):
    s = new_session(client)
    url = f"/api/v1/sessions/{s['id']}/guidance"
    t0 = time.monotonic()
    for i in range(30):
        while time.monotonic() < t0 + i / 30:
            time.sleep(0.002)
        assert client.post(url, headers=auth(s), json={"world_from_cam": cell_pose(s)}).status_code == 200


# ---------------------------------------------------------------- everything else


def test_unknown_routes_and_methods_are_json_errors(client):
    assert_error(client.get("/api/v1/nothing-here"), 404, "not_found")
    r = client.put("/api/v1/sessions")
    assert_error(r, 405, "method_not_allowed")
    assert "POST" in r.headers.get("Allow", "")


def test_cors_is_off(client):
    s = new_session(client)
    headers = {**auth(s), "Origin": "https://evil.example"}
    r = client.get(f"/api/v1/sessions/{s['id']}", headers=headers)
    assert r.status_code == 200 and "Access-Control-Allow-Origin" not in r.headers
    pre = client.options(
        f"/api/v1/sessions/{s['id']}/views",
        headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"},
    )
    assert "Access-Control-Allow-Origin" not in pre.headers
    assert r.headers["X-Content-Type-Options"] == "nosniff" and r.headers["Cache-Control"] == "private, no-store"


def test_dashboard_client_and_ca(client, app, tmp_path):
    page = client.get("/")
    assert page.status_code == 200 and b"Vantage" in page.data and b"dashboard.js" in page.data
    js = client.get("/static/dashboard.js")
    assert js.status_code == 200 and "javascript" in js.mimetype
    assert client.get("/client").status_code == 308
    shell = client.get("/client/")
    assert shell.status_code == 200 and shell.mimetype == "text/html"
    manifest = client.get("/client/manifest.webmanifest")
    assert manifest.status_code == 200 and manifest.mimetype == "application/manifest+json"
    assert client.get("/client/js/app.js").mimetype == "text/javascript"
    assert client.get("/client/../server/app/__init__.py").status_code == 404
    assert client.get("/client/%2e%2e/pyproject.toml").status_code == 404
    assert_error(client.get("/ca.crt"), 404)
    ca = tmp_path / "ca.crt"
    ca.write_bytes(b"-----BEGIN CERTIFICATE-----\n")
    app.config["CA_CERT"] = str(ca)
    r = client.get("/ca.crt")
    assert r.status_code == 200 and r.data == ca.read_bytes() and r.mimetype == "application/x-x509-ca-cert"


def test_health_and_server_timing(client):
    r = client.get("/api/v1/health")
    assert r.json["ok"] is True
    assert r.headers["Server-Timing"].startswith("app;dur=") and float(r.headers["Server-Timing"][8:]) >= 0
