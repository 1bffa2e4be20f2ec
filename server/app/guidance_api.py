"""The live guidance endpoint: phone pose in, Instruction (DESIGN.md) out, from a per-session Coach.

This is the hot path (10-30 Hz per phone): it reads only the in-memory session and persists the coach state
at most once a second.
"""

from __future__ import annotations

import logging
import sqlite3
import time

import numpy as np
from flask import Blueprint, current_app, jsonify, request

from server.app import plans
from server.app.core import LiveSession, authorize, service
from server.app.errors import ApiError
from server.app.validation import ar_session_id, bad, json_body, rigid_column_major

bp = Blueprint("guidance", __name__, url_prefix="/api/v1")
log = logging.getLogger("vantage.server")

MODES = ("capture", "final")


def rate_limit(live: LiveSession, hz: float, burst: float) -> None:
    """Token bucket per session: ``hz`` requests a second, bursts of ``burst``; 429 beyond."""
    now = time.monotonic()
    with live.lock:
        live.tokens = min(burst, live.tokens + (now - live.refilled) * hz)
        live.refilled = now
        if live.tokens < 1.0:
            retry = (1.0 - live.tokens) / hz
            raise ApiError(
                429,
                f"more than {hz:g} guidance requests a second for this session; slow down",
                headers={"Retry-After": str(max(1, int(np.ceil(retry))))},
            )
        live.tokens -= 1.0


def plain(value):
    """JSON-ready copy (numpy scalars and arrays become Python numbers and lists)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _done_instruction(text: str) -> dict:
    return {
        "aligned": False,
        "capture": False,
        "position_error_m": 0.0,
        "angle_error_deg": 0.0,
        "steps": [{"action": "hold", "amount": 0, "unit": ""}],
        "text": text,
        "velocity": {"linear_mps": [0.0, 0.0, 0.0], "angular_dps": [0.0, 0.0, 0.0], "frame": "camera"},
    }


# the least error a relocalized session's scene_from_ar is taken to have (e2e: 0.1-1.6 cm)
REGISTRATION_ALLOWANCE_M = 0.01
REGISTRATION_COVERAGE = 2.0  # the allowance is this many times the registration's expected (RMS) error: in the e2e
#                              runs the true error was 0.2-1.6x the expected one


def registration_allowance(live: LiveSession, ar_session: str | None) -> float:
    """How far off a pose of ``ar_session`` may be in the scene frame because of its registration: 0 for the
    session that defined the frame; else REGISTRATION_COVERAGE times the fit's expected error (the relocalization
    photos' spread and their own uncertainty), at least REGISTRATION_ALLOWANCE_M."""
    if ar_session is None:
        return 0.0
    with live.lock:
        scene_from_ar = live.ar_frames.get(ar_session)
        error_m = live.ar_frame_errors.get(ar_session)
    if scene_from_ar is None or np.allclose(np.asarray(scene_from_ar, dtype=np.float64), np.eye(4)):
        return 0.0
    return max(REGISTRATION_ALLOWANCE_M, REGISTRATION_COVERAGE * float(error_m or 0.0))


@bp.post("/sessions/<session_id>/guidance")
def guidance(session_id: str):
    live = authorize(session_id)
    cfg = current_app.config
    rate_limit(live, float(cfg["GUIDANCE_HZ"]), float(cfg["GUIDANCE_BURST"]))
    doc = json_body(request)
    mode = doc.get("mode", "capture")
    if mode not in MODES:
        raise bad("mode", f"must be one of {list(MODES)}")
    if doc.get("world_from_cam") is None:
        raise bad("world_from_cam", "is required (16 numbers, column-major)")
    from guidance.frames import matrix_from_column_major
    from server.app.ar_sessions import scene_pose
    from server.app.phones import check_phone, phone_id

    ar_session = ar_session_id(doc["ar_session"]) if doc.get("ar_session") is not None else None
    current = matrix_from_column_major(scene_pose(live, ar_session, rigid_column_major(doc["world_from_cam"])))
    phone = phone_id(doc["phone"]) if doc.get("phone") is not None else None
    allowance_m = registration_allowance(live, ar_session)  # (takes the session's lock itself)
    with live.lock:
        check_phone(live, phone)
        coverage = dict(live.coverage)
        if mode == "capture":
            if live.plan is None:
                raise ApiError(409, "the session has no capture plan", code="no_plan")
            if coverage["next"] is None:
                out = _done_instruction("All planned views are captured: find the best view")
                out.update(mode=mode, target=None, done=True, coverage=coverage)
                return jsonify(out)
            target_key: tuple = ("cell", coverage["next"])
            target = plans.cell_world_from_cam(live.plan, coverage["next"])
        else:
            if live.target_problem:
                raise ApiError(409, live.target_problem, code="bad_target")
            if live.best_world_from_cam is None:
                raise ApiError(
                    409,
                    "there is no recommended pose in the phone's frame yet; run the recommendation",
                    code="no_recommendation",
                )
            target_key = (live.target_kind,)  # "best" (the recommended move) or "photo" (back to the kept photo)
            target = live.best_world_from_cam
        if live.coach is None:
            live.coach = plans.new_coach(cfg)
        # a relocalized AR session's poses carry the registration's error too: its photos are taken closer to the
        # target, so that they still land within the tolerance in the scene frame
        base = live.coach.config["capture_fraction"]  # as configured; only this request's value changes
        live.coach.capture_fraction = max(0.25 * base, base - allowance_m / live.coach.tolerance_m)
        # a new target (next cell, or the recommended pose) is noticed by the coach itself, which keeps its smoothing
        live.coach_mode, live.coach_target = mode, target_key
        out = plain(live.coach.update(current, target, time.time()))
        save = time.monotonic() - live.coach_saved > 1.0  # the hot path writes to disk at most once a second
        if save:
            live.coach_saved = time.monotonic()
            state = plans.coach_to_state(live.coach)
    if save:  # best-effort: a full disk or a locked database must not cost the phone its instruction
        try:
            with service().db.transaction() as conn:
                conn.execute("UPDATE sessions SET coach_state = ? WHERE id = ?", (state, session_id))
        except (sqlite3.Error, OSError) as exc:
            log.warning("session %s: coach state not saved (%s)", session_id, exc)
    out.update(mode=mode, target=target_key[1] if mode == "capture" else target_key[0], done=False, coverage=coverage)
    return jsonify(out)
