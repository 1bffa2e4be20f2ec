"""AR sessions: each WebXR session of the phone has its own world origin; its poses count only once registered.

The first AR session of a Vantage session defines the scene frame. A later one (Exit + Start AR, a reload, Android
ending the session, another day) is registered by relocalization: the phone sends 1-3 photos with their poses in
the new AR world, each is localized against the basis views (server/pipeline/locate.py, in the localizer's own
process), and the rigid ``scene_from_ar`` that agrees with them (guidance/relocalize.py) converts that session's
poses from then on. Before there are enough views to localize against, the user re-anchors explicitly: standing at
the first photo's spot, or starting the grid again. Until then every pose of that AR session is refused with 409
``ar_session_unregistered``: never a silent mix of two worlds.
"""

from __future__ import annotations

import json
import time

import numpy as np
from flask import Blueprint, jsonify, request

from server.app import plans
from server.app.core import LiveSession, authorize, service
from server.app.errors import ApiError
from server.app.storage import atomic_write_bytes, new_id
from server.app.validation import ar_session_id, bad, json_body, rigid_column_major

bp = Blueprint("ar_sessions", __name__, url_prefix="/api/v1")

MIN_VIEWS_TO_LOCALIZE = 3  # fewer basis views triangulate too little to localize against
MAX_PHOTOS = 12  # relocalization photos kept per AR session (the fit uses the latest localized ones)
FIT_PHOTOS = 3


def unregistered(ar_session: str) -> ApiError:
    return ApiError(
        409,
        f"the AR session {ar_session} is not registered to this scene yet: point the phone at the "
        "subject so it can find where it is (relocalize)",
        code="ar_session_unregistered",
    )


def scene_pose(live: LiveSession, ar_session: str | None, world_from_cam16: list[float]) -> list[float]:
    """A phone pose (16, column-major, in its AR session's world) in the scene frame.

    Without ``ar_session`` (API clients from before AR sessions) the pose is taken to be in the scene frame, but only
    while the Vantage session has no registered AR session: after that an unlabelled pose could be from any world.
    """
    from guidance.relocalize import to_scene

    with live.lock:
        frames = dict(live.ar_frames)
    if ar_session is None:
        if frames:
            raise bad("ar_session", "is required: this session's poses come from registered AR sessions")
        return world_from_cam16
    scene_from_ar = frames.get(ar_session)
    if scene_from_ar is None:
        raise unregistered(ar_session)
    return to_scene(scene_from_ar, world_from_cam16)


def posed_views(session_id: str) -> list:
    rows = service().db.query("SELECT * FROM views WHERE session_id = ? ORDER BY seq", (session_id,))
    return [(r, json.loads(r["meta_json"])) for r in rows if "world_from_cam" in json.loads(r["meta_json"])]


def map_spec(session_id: str, views) -> dict:
    from server.app.jobs import view_camera

    storage = service().storage
    spec_views = []
    for row, meta in views:
        K, cam_from_world = view_camera(meta, row["width"], row["height"])
        spec_views.append(
            {
                "id": row["id"],
                "path": str(storage.file(session_id, row["file"])),
                "K": K.tolist(),
                "cam_from_world": cam_from_world.tolist(),
            }
        )
    return {"key": session_id, "views": spec_views}


def _row(session_id: str, ar_session: str):
    return service().db.one("SELECT * FROM ar_sessions WHERE session_id = ? AND id = ?", (session_id, ar_session))


def _status(session_id: str, row, views=None) -> dict:
    views = posed_views(session_id) if views is None else views
    photos = json.loads(row["photos_json"]) if row is not None else []
    out = {
        "ar_session": row["id"],
        "registered": row["registered"] is not None,
        "method": row["method"],
        "scene_from_ar": json.loads(row["scene_from_ar_json"]) if row["scene_from_ar_json"] else None,
        "registration_error_m": row["registration_error_m"],
        "photos": len(photos),
        "localized": sum(1 for p in photos if p.get("success")),
    }
    if row["registered"] is None:
        first = views[0] if views else None
        out["relocalize"] = {
            "possible": len(views) >= MIN_VIEWS_TO_LOCALIZE,
            "views": len(views),
            "min_views": MIN_VIEWS_TO_LOCALIZE,
            "first_view": None
            if first is None
            else {
                "id": first[0]["id"],
                "world_from_cam": first[1]["world_from_cam"],
                "thumb_url": f"/api/v1/sessions/{session_id}/views/{first[0]['id']}/thumb.jpg",
                "image_url": f"/api/v1/sessions/{session_id}/views/{first[0]['id']}/image",
            },
        }
    return out


def _register(
    session_id: str, ar_session: str, method: str, scene_from_ar: np.ndarray, photos=None, error_m: float | None = None
) -> None:
    v = service()
    with v.db.transaction() as conn:
        conn.execute(
            "INSERT OR IGNORE INTO ar_sessions (session_id, id, created) VALUES (?, ?, ?)",
            (session_id, ar_session, time.time()),
        )
        conn.execute(
            "UPDATE ar_sessions SET registered = ?, method = ?, scene_from_ar_json = ?, registration_error_m "
            "= ?" + (", photos_json = ?" if photos is not None else "") + " WHERE session_id = ? AND id = ?",
            (
                time.time(),
                method,
                json.dumps(np.asarray(scene_from_ar).tolist()),
                error_m,
                *([json.dumps(photos)] if photos is not None else []),
                session_id,
                ar_session,
            ),
        )


@bp.post("/sessions/<session_id>/ar-sessions")
def start_ar_session(session_id: str):
    """The phone started an AR session: while no posed view is stored, it defines the scene frame (the plan is
    anchored in it); after that it needs relocalization (or an explicit re-anchoring) first."""
    live = authorize(session_id)
    doc = json_body(request)
    ar_session = ar_session_id(doc.get("ar_session"))
    v = service()
    row = _row(session_id, ar_session)
    if row is None:
        views = posed_views(session_id)
        origin = not views  # no pose stored yet: nothing to mix with, so this AR world becomes the scene frame
        with v.db.transaction() as conn:
            if origin:  # (an earlier AR session without photos defined a frame nothing uses any more)
                conn.execute("DELETE FROM ar_sessions WHERE session_id = ?", (session_id,))
            conn.execute(
                "INSERT OR IGNORE INTO ar_sessions (session_id, id, created, registered, method,"
                " scene_from_ar_json) VALUES (?, ?, ?, ?, ?, ?)",
                (
                    session_id,
                    ar_session,
                    time.time(),
                    time.time() if origin else None,
                    "origin" if origin else None,
                    json.dumps(np.eye(4).tolist()) if origin else None,
                ),
            )
        v.refresh(live)
        row = _row(session_id, ar_session)
        if row["registered"] is None and len(views) >= MIN_VIEWS_TO_LOCALIZE:
            v.relocalizer.warm(map_spec(session_id, views))  # the map is ready by the time the first photo comes
        return jsonify(_status(session_id, row, views)), 201
    return jsonify(_status(session_id, row))


@bp.get("/sessions/<session_id>/ar-sessions/<ar_session>")
def get_ar_session(session_id: str, ar_session: str):
    authorize(session_id)
    row = _row(session_id, ar_session)
    if row is None:
        raise ApiError(404, "no such AR session in this session; start it first (POST .../ar-sessions)")
    return jsonify(_status(session_id, row))


@bp.post("/sessions/<session_id>/ar-sessions/<ar_session>/photos")
def relocalize_photo(session_id: str, ar_session: str):
    """A photo of the subject with its pose in the new AR world: localized, and the AR session registered once the
    localized photos agree on one ``scene_from_ar``."""
    from guidance.relocalize import fit
    from server.app.jobs import view_camera
    from server.app.uploads import read_upload

    live = authorize(session_id)
    v = service()
    row = _row(session_id, ar_session)
    if row is None:
        raise ApiError(404, "no such AR session in this session; start it first (POST .../ar-sessions)")
    data, fmt, width, height, meta = read_upload()
    if row["registered"] is not None:
        return jsonify(_status(session_id, row))
    if "world_from_cam" not in meta:
        raise bad("world_from_cam", "is required (16 numbers, column-major): the photo's pose in the new AR world")
    views = posed_views(session_id)
    if len(views) < MIN_VIEWS_TO_LOCALIZE:
        raise ApiError(
            409,
            f"only {len(views)} photo(s) so far, too few to find where the phone is: stand where the "
            "first photo was taken, or start the grid again",
            code="relocalization_unavailable",
        )
    K, _ = view_camera(meta, width, height)
    rel = f"relocalize/{new_id()}.{'png' if fmt == 'png' else 'jpg'}"
    path = v.storage.file(session_id, rel)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)
    t0 = time.perf_counter()
    result = v.relocalizer.localize({**map_spec(session_id, views), "photo": str(path), "K": K.tolist()})
    seconds = time.perf_counter() - t0
    v.storage.remove_file(session_id, rel)
    photo = {
        "success": bool(result.get("success")),
        "inliers": result.get("inliers", 0),
        "matches": result.get("matches", 0),
        "message": result.get("message", ""),
        "cam_from_world": result.get("cam_from_world"),
        "ar_world_from_cam": meta["world_from_cam"],
        "centre_std_m": result.get("centre_std_m"),
        "seconds": round(seconds, 3),
    }
    with v.db.transaction() as conn:
        photos = json.loads(
            conn.execute(
                "SELECT photos_json FROM ar_sessions WHERE session_id = ? AND id = ?", (session_id, ar_session)
            ).fetchone()[0]
        )
        photos = (photos + [photo])[-MAX_PHOTOS:]
        conn.execute(
            "UPDATE ar_sessions SET photos_json = ? WHERE session_id = ? AND id = ?",
            (json.dumps(photos), session_id, ar_session),
        )
    good = [p for p in photos if p["success"]][-FIT_PHOTOS:]
    reg = fit(
        [np.asarray(p["cam_from_world"]) for p in good],
        [p["ar_world_from_cam"] for p in good],
        centre_std_m=[p.get("centre_std_m") for p in good],
    )
    if reg.ok:
        assert reg.scene_from_ar is not None  # (a registration that is ok has one)
        _register(session_id, ar_session, "relocalized", reg.scene_from_ar, error_m=reg.expected_error_m)
        v.refresh(live)
    out = _status(session_id, _row(session_id, ar_session), views)
    out.update(
        photo={k: photo[k] for k in ("success", "inliers", "matches", "message", "seconds")},
        fit=reg.to_json() if len(good) >= 2 else None,
        message="Found: the phone knows where it is again"
        if reg.ok
        else (
            photo["message"]
            if not photo["success"]
            else (reg.reason if len(good) >= 2 else "One more photo from a slightly different spot")
        ),
    )
    return jsonify(out)


@bp.post("/sessions/<session_id>/ar-sessions/<ar_session>/reanchor")
def reanchor(session_id: str, ar_session: str):
    """Before relocalization is possible: ``how = "first_photo"`` (the phone stands where the first photo was taken,
    as it was taken) or ``"restart"`` (the few photos so far are discarded and the grid starts again here)."""
    from guidance.relocalize import first_photo_spot

    live = authorize(session_id)
    doc = json_body(request)
    how = doc.get("how")
    if how not in ("first_photo", "restart"):
        raise bad("how", "must be 'first_photo' or 'restart'")
    if doc.get("world_from_cam") is None:
        raise bad("world_from_cam", "is required (16 numbers, column-major): the phone's pose now")
    here = rigid_column_major(doc["world_from_cam"])
    v = service()
    if _row(session_id, ar_session) is None:
        raise ApiError(404, "no such AR session in this session; start it first (POST .../ar-sessions)")
    views = posed_views(session_id)
    if how == "first_photo":
        if not views:
            raise ApiError(409, "there is no photo yet to go back to; start the grid again", code="no_views")
        _register(session_id, ar_session, "first_photo", first_photo_spot(views[0][1]["world_from_cam"], here))
        v.refresh(live)
        return jsonify(_status(session_id, _row(session_id, ar_session)))
    if len(views) >= MIN_VIEWS_TO_LOCALIZE:
        raise ApiError(
            409,
            f"this session already has {len(views)} photos: relocalize instead of discarding them",
            code="relocalization_possible",
        )
    row = v.db.first("SELECT options_json FROM sessions WHERE id = ?", (session_id,))
    plan = plans.make_plan(here, json.loads(row["options_json"]))
    rows = v.db.query("SELECT id, file, thumb FROM views WHERE session_id = ?", (session_id,))
    with v.db.transaction() as conn:
        conn.execute("DELETE FROM views WHERE session_id = ?", (session_id,))
        conn.execute("DELETE FROM ar_sessions WHERE session_id = ? AND id != ?", (session_id, ar_session))
        conn.execute(
            "UPDATE sessions SET plan_json = ?, coach_state = NULL WHERE id = ?", (plans.plan_to_json(plan), session_id)
        )
    _register(session_id, ar_session, "origin", np.eye(4), photos=[])
    for r in rows:
        v.storage.remove_file(session_id, r["file"])
        v.storage.remove_file(session_id, r["thumb"])
    with live.lock:
        live.coach = None
    v.refresh(live)
    out = _status(session_id, _row(session_id, ar_session))
    with live.lock:
        out.update(plan=plan.to_json(), coverage=dict(live.coverage))
    return jsonify(out)
