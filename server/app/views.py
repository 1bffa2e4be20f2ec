"""Uploads: basis views (with pose and intrinsics) and the final photo; their images and thumbnails."""

from __future__ import annotations

import hashlib
import json
import time

from flask import Blueprint, current_app, jsonify, send_file

from server.app.core import authorize, service, session_row
from server.app.errors import ApiError
from server.app.sessions import view_json
from server.app.storage import atomic_write_bytes, new_id
from server.app.uploads import read_upload
from server.app.validation import IMAGE_FORMATS, thumbnail_jpeg

bp = Blueprint("views", __name__, url_prefix="/api/v1")


def to_scene_frame(live, meta: dict) -> dict:
    """The upload's meta with its pose in the scene frame (409 for an AR session not registered yet); the pose as
    the phone sent it stays beside it as ``ar_session_world_from_cam``."""
    from server.app.ar_sessions import scene_pose

    if "world_from_cam" not in meta:
        return meta
    scene = scene_pose(live, meta.get("ar_session"), meta["world_from_cam"])
    if meta.get("ar_session") is None:
        return meta
    return {**meta, "world_from_cam": scene, "ar_session_world_from_cam": meta["world_from_cam"]}


def warm_relocalizer(session_id: str) -> None:
    """Keep the session's localization map up to date as views arrive (in the localizer's process, at low priority),
    so that a new AR session is relocalized in about a second instead of waiting for the whole map."""
    from server.app.ar_sessions import MIN_VIEWS_TO_LOCALIZE, map_spec, posed_views

    views = posed_views(session_id)
    if len(views) >= MIN_VIEWS_TO_LOCALIZE:
        service().relocalizer.warm(map_spec(session_id, views))


def ensure_room(v, nbytes: int) -> None:
    full = v.storage.room_for(nbytes)
    if full:
        raise ApiError(507, full, code="insufficient_storage")


def session_gone(v, session_id: str) -> ApiError:
    """The session was deleted while this request ran: no folder of it may stay behind."""
    v.storage.remove_tree(v.storage.session_dir(session_id))
    return ApiError(404, "no such session (it was deleted while this upload was in flight)")


def _coverage(live) -> dict:
    with live.lock:
        return dict(live.coverage)


@bp.post("/sessions/<session_id>/views")
def upload_view(session_id: str):
    live = authorize(session_id)
    v = service()
    max_views = current_app.config["MAX_VIEWS"]
    data, fmt, width, height, meta = read_upload()
    key = meta.get("idempotency_key")

    def existing():
        if key is None:
            return None
        return v.db.one("SELECT * FROM views WHERE session_id = ? AND idempotency_key = ?", (session_id, key))

    def duplicate(row):
        return jsonify(
            {
                "id": row["id"],
                "view": view_json(session_id, row),
                "coverage": _coverage(live),
                "view_count": count(),
                "duplicate": True,
            }
        ), 200

    def count() -> int:
        return v.db.first("SELECT COUNT(*) AS n FROM views WHERE session_id = ?", (session_id,))["n"]

    row = existing()
    if row is not None:
        return duplicate(row)
    meta = to_scene_frame(live, meta)
    if count() >= max_views:
        raise ApiError(413, f"this session already has {max_views} views, the limit; delete some first")
    ensure_room(v, len(data))
    view_id = new_id()
    ext = IMAGE_FORMATS[fmt][0]
    file_rel, thumb_rel = f"views/{view_id}.{ext}", f"thumbs/{view_id}.jpg"
    stored: object = None  # None, "gone", True (stored now) or the row stored before (same idempotency key)
    try:
        thumb = thumbnail_jpeg(data)
        try:
            atomic_write_bytes(v.storage.file(session_id, file_rel), data)
            atomic_write_bytes(v.storage.file(session_id, thumb_rel), thumb)
        except FileNotFoundError:  # a delete removed the folder while these were written?
            if v.db.one("SELECT 1 FROM sessions WHERE id = ?", (session_id,)) is not None:
                raise
            stored = "gone"
            raise session_gone(v, session_id) from None
        with v.db.transaction() as conn:
            if conn.execute("SELECT 1 FROM sessions WHERE id = ?", (session_id,)).fetchone() is None:
                stored = "gone"
                raise session_gone(v, session_id)
            again = existing()
            n = conn.execute(
                "SELECT COUNT(*), COALESCE(MAX(seq), -1) FROM views WHERE session_id = ?", (session_id,)
            ).fetchone()
            if again is None and n[0] < max_views:
                conn.execute(
                    "INSERT INTO views (id, session_id, seq, idempotency_key, created, file, thumb, width, "
                    "height,"
                    " bytes, sha256, meta_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        view_id,
                        session_id,
                        n[1] + 1,
                        key,
                        time.time(),
                        file_rel,
                        thumb_rel,
                        width,
                        height,
                        len(data),
                        hashlib.sha256(data).hexdigest(),
                        json.dumps(meta),
                    ),
                )
                stored = True
            else:
                stored = again
    finally:
        if stored is not True:
            v.storage.remove_file(session_id, file_rel)
            v.storage.remove_file(session_id, thumb_rel)
            if stored == "gone" or v.db.one("SELECT 1 FROM sessions WHERE id = ?", (session_id,)) is None:
                v.storage.remove_tree(v.storage.session_dir(session_id))
    if stored is True:
        v.storage.count(len(data) + len(thumb))
    if stored is None:
        raise ApiError(413, f"this session already has {max_views} views, the limit; delete some first")
    if stored is not True:
        return duplicate(stored)
    v.refresh(live)
    if "world_from_cam" in meta:
        warm_relocalizer(session_id)
    row = v.db.one("SELECT * FROM views WHERE id = ?", (view_id,))
    if row is None:  # stored, then its session was deleted before this answer
        raise session_gone(v, session_id)
    body = {
        "id": view_id,
        "view": view_json(session_id, row),
        "coverage": _coverage(live),
        "view_count": count(),
        "duplicate": False,
    }
    return jsonify(body), 201, {"Location": f"/api/v1/sessions/{session_id}/views/{view_id}/image"}


@bp.delete("/sessions/<session_id>/views/<view_id>")
def delete_view(session_id: str, view_id: str):
    live = authorize(session_id)
    row = session_row("views", session_id, view_id)
    v = service()
    with v.db.transaction() as conn:
        conn.execute("DELETE FROM views WHERE id = ?", (row["id"],))
    v.storage.remove_file(session_id, row["file"])
    v.storage.remove_file(session_id, row["thumb"])
    v.refresh(live)
    count = v.db.first("SELECT COUNT(*) AS n FROM views WHERE session_id = ?", (session_id,))["n"]
    return jsonify({"deleted": row["id"], "coverage": _coverage(live), "view_count": count})


@bp.get("/sessions/<session_id>/views/<view_id>/image")
def view_image(session_id: str, view_id: str):
    authorize(session_id)
    row = session_row("views", session_id, view_id)
    path = service().storage.file(session_id, row["file"])
    mimetype = "image/png" if path.suffix == ".png" else "image/jpeg"
    return send_file(path, mimetype=mimetype, max_age=0)


@bp.get("/sessions/<session_id>/views/<view_id>/thumb.jpg")
def view_thumb(session_id: str, view_id: str):
    authorize(session_id)
    row = session_row("views", session_id, view_id)
    return send_file(service().storage.file(session_id, row["thumb"]), mimetype="image/jpeg", max_age=3600)


@bp.post("/sessions/<session_id>/final")
def upload_final(session_id: str):
    live = authorize(session_id)
    v = service()
    data, fmt, width, height, meta = read_upload()
    meta = to_scene_frame(live, meta)
    ensure_room(v, len(data))
    ext = IMAGE_FORMATS[fmt][0]
    file_rel = f"final-{new_id()}.{ext}"
    final = {
        "file": file_rel,
        "width": width,
        "height": height,
        "bytes": len(data),
        "created": time.time(),
        "sha256": hashlib.sha256(data).hexdigest(),
        **{k: meta[k] for k in ("world_from_cam", "timestamp", "ar_session", "ar_session_world_from_cam") if k in meta},
    }
    written = False
    try:
        try:
            atomic_write_bytes(v.storage.file(session_id, file_rel), data)
        except FileNotFoundError:  # a delete removed the folder while it was written?
            if v.db.one("SELECT 1 FROM sessions WHERE id = ?", (session_id,)) is not None:
                raise
            raise session_gone(v, session_id) from None
        with v.db.transaction() as conn:
            row = conn.execute("SELECT final_json FROM sessions WHERE id = ?", (session_id,)).fetchone()
            if row is None:
                raise session_gone(v, session_id)
            old = row[0]
            conn.execute("UPDATE sessions SET final_json = ? WHERE id = ?", (json.dumps(final), session_id))
            written = True
    finally:
        if not written:
            v.storage.remove_file(session_id, file_rel)
            if v.db.one("SELECT 1 FROM sessions WHERE id = ?", (session_id,)) is None:
                v.storage.remove_tree(v.storage.session_dir(session_id))
    v.storage.count(len(data))
    if old:
        v.storage.remove_file(session_id, json.loads(old)["file"])
    body = {k: final[k] for k in ("width", "height", "bytes", "created", "sha256")}
    body["image_url"] = f"/api/v1/sessions/{session_id}/final/image"
    return jsonify({"final": body}), 201


@bp.get("/sessions/<session_id>/final/image")
def final_image(session_id: str):
    authorize(session_id)
    row = service().db.one("SELECT final_json FROM sessions WHERE id = ?", (session_id,))
    if not row or not row["final_json"]:
        raise ApiError(404, "no final photo yet")
    final = json.loads(row["final_json"])
    path = service().storage.file(session_id, final["file"])
    return send_file(path, mimetype="image/png" if path.suffix == ".png" else "image/jpeg", max_age=0)
