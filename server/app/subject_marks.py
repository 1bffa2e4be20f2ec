"""The user's marks of the subject: the phone's pose each time its centre was pointed at the subject ("Mark subject").

Each mark is stored in the scene frame (mapped from its AR session like a view's pose); a job writes them into
scene.json as ``"subject": {"marks": [cam_from_world, ...]}``, and the recommender's subject is then what they point
at (``server.pipeline.subject.marked_center``): two marks from different places are triangulated, one meets the
first sparse points along its axis.
"""

from __future__ import annotations

import json
import time

from flask import Blueprint, jsonify, request

from server.app.core import authorize, service
from server.app.jobs import marks_of, scene_subject
from server.app.validation import ar_session_id, bad, json_body, rigid_column_major

bp = Blueprint("subject_marks", __name__, url_prefix="/api/v1")

MAX_MARKS = 20  # the newest are kept: a user who marks again and again means the latest


def _reply(marks: list[dict], status: int):
    return jsonify({"marks": len(marks), "subject": scene_subject(marks)}), status


@bp.post("/sessions/<session_id>/subject")
def mark_subject(session_id: str):
    """Add a mark: ``{"world_from_cam": 16 numbers (the viewer pose, column-major), "ar_session": id}``."""
    live = authorize(session_id)
    doc = json_body(request)
    if doc.get("world_from_cam") is None:
        raise bad(
            "world_from_cam", "is required: the phone's pose (16 numbers, column-major) when it pointed at the subject"
        )
    from server.app.ar_sessions import scene_pose

    ar_session = ar_session_id(doc["ar_session"]) if doc.get("ar_session") is not None else None
    pose = scene_pose(live, ar_session, rigid_column_major(doc["world_from_cam"]))
    v = service()
    with v.db.transaction() as conn:
        row = conn.execute("SELECT subject_json FROM sessions WHERE id = ?", (session_id,)).fetchone()
        marks = (
            marks_of(row["subject_json"]) + [{"world_from_cam": [float(x) for x in pose], "created": time.time()}]
        )[-MAX_MARKS:]
        conn.execute("UPDATE sessions SET subject_json = ? WHERE id = ?", (json.dumps(marks), session_id))
    return _reply(marks, 201)


@bp.delete("/sessions/<session_id>/subject")
def clear_subject(session_id: str):
    """Forget the marks: the recommender goes back to estimating the subject from the views alone."""
    authorize(session_id)
    with service().db.transaction() as conn:
        conn.execute("UPDATE sessions SET subject_json = NULL WHERE id = ?", (session_id,))
    return _reply([], 200)
