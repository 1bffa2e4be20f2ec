"""One phone guides a session at a time: the pairing link may be opened on two phones, but live guidance (and
its smoothing state) belongs to one; another phone is told so and may take over explicitly.

Kept in memory (the live session): after a server restart the first phone to ask is the active one.
"""

from __future__ import annotations

import time

from flask import Blueprint, jsonify, request

from server.app.core import LiveSession, authorize
from server.app.errors import ApiError
from server.app.validation import bad, json_body

bp = Blueprint("phones", __name__, url_prefix="/api/v1")

IDLE_S = 300.0  # an active phone silent this long (closed, asleep) no longer holds the session (a recommendation
# job can take minutes without guidance requests, so this is generous; taking over is one tap anyway)


def phone_id(value) -> str:
    if not isinstance(value, str) or not 0 < len(value) <= 64 or not value.isprintable():
        raise bad("phone", "must be a printable string of 1 to 64 characters")
    return value


def busy(live: LiveSession) -> ApiError:
    return ApiError(
        409,
        "another phone is guiding this session; take over on this phone to continue here",
        code="another_phone_active",
    )


def check_phone(live: LiveSession, phone: str | None) -> None:
    """Called with ``live.lock`` held on the guidance path: the active phone (or a free session) goes on; a new
    active phone starts with fresh guidance state."""
    if phone is None:
        return  # an API client from before phone ids: it shares the session as before
    now = time.monotonic()
    if live.phone is not None and live.phone != phone and now - live.phone_seen < IDLE_S:
        raise busy(live)
    if live.phone != phone:
        live.phone, live.coach = phone, None  # the previous phone's smoothing must not steer this one
    live.phone_seen = now


@bp.post("/sessions/<session_id>/phone")
def claim(session_id: str):
    """``{"phone": id, "take_over": bool}``: become the session's active phone (409 another_phone_active while
    another phone is active, unless ``take_over``)."""
    live = authorize(session_id)
    doc = json_body(request)
    phone = phone_id(doc.get("phone"))
    take_over = doc.get("take_over", False)
    if not isinstance(take_over, bool):
        raise bad("take_over", "must be true or false")
    with live.lock:
        if take_over and live.phone != phone:
            live.phone = None
        check_phone(live, phone)
    return jsonify({"phone": phone, "active": True})
