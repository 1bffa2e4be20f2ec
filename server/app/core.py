"""The per-app service object (database, storage, job pool, live session cache) and the token check."""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from flask import current_app, request

from server.app.db import Database
from server.app.errors import ApiError
from server.app.storage import Quota, Storage, is_id

if TYPE_CHECKING:
    from guidance.coach import Coach

log = logging.getLogger("vantage.server")


def client_address() -> str:
    """The client's address for per-client limits: waitress takes it from the X-Forwarded-For header the front end
    (server.app.httpserver) sets on every request, replacing any the client sent; only the front end can reach
    waitress's socket. With the test client it is the test client's ``remote_addr``."""
    return request.remote_addr or "unknown"


class RateLimiter:
    """Token buckets per key (a client address): ``per_minute`` requests a minute, bursts of ``per_minute``.

    One process, one limit on one route, the same bucket the guidance limit uses: twenty lines, no extra package.
    Full buckets are forgotten, so a stranger with many addresses cannot grow the table without bound.
    """

    def __init__(self, per_minute: float):
        self.rate, self.burst = per_minute / 60.0, float(per_minute)
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, key: str) -> float:
        """0 when allowed; else the seconds until the next request would be."""
        now = time.monotonic()
        with self._lock:
            tokens, then = self._buckets.get(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - then) * self.rate)
            if tokens < 1.0:
                self._buckets[key] = (tokens, now)
                return (1.0 - tokens) / self.rate
            self._buckets[key] = (tokens - 1.0, now)
            if len(self._buckets) > 10_000:
                self._buckets = {
                    k: (t, w) for k, (t, w) in self._buckets.items() if t + (now - w) * self.rate < self.burst
                }
            return 0.0


def token_digest(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


@dataclass
class LiveSession:
    """What the hot guidance path needs, kept in memory so a pose update touches no disk."""

    id: str
    token_sha256: str
    plan: object | None = None  # guidance.plan.CapturePlan
    coverage: dict = field(default_factory=lambda: {"done": [], "total": 0, "next": None})
    best_world_from_cam: np.ndarray | None = None  # 4x4 GL: the guidance target (result "target", else "best")
    target_kind: str = "best"  # "best" (the recommended move) or "photo" (decision keep_photo: back to a photo)
    target_problem: str | None = None  # why the result's target cannot be guided to (a malformed pose), if so
    ar_frames: dict = field(default_factory=dict)  # AR session id -> scene_from_ar (4x4) of the registered ones
    ar_frame_errors: dict = field(default_factory=dict)  # AR session id -> its registration's expected error (m)
    phone: str | None = None  # the phone that guides this session now (server/app/phones.py)
    phone_seen: float = 0.0
    coach: Coach | None = None  # the active phone's
    coach_mode: str | None = None
    coach_target: object = None
    coach_saved: float = 0.0
    tokens: float = 0.0
    refilled: float = field(default_factory=time.monotonic)
    last_used: float = field(default_factory=time.time)  # kept here; written to the database by upkeep
    lock: threading.Lock = field(default_factory=threading.Lock)


class Vantage:
    """Everything one Flask app holds: reached from handlers through :func:`service`."""

    def __init__(self, config: dict):
        self.config = config
        self.db = Database(config["DATA_DIR"] / "vantage.sqlite3")
        quota_gb = config.get("QUOTA_GB")
        self.storage = Storage(
            config["DATA_DIR"],
            Quota(
                max_bytes=int(quota_gb * 1e9) if quota_gb else None,
                min_free_fraction=float(config.get("MIN_FREE_FRACTION", 0.10)),
            ),
        )
        self.storage.remove_orphans(self.db)
        self.session_limiter = RateLimiter(float(config["SESSIONS_PER_MINUTE"]))
        self._live: dict[str, LiveSession] = {}
        self._live_lock = threading.Lock()
        self._upkept = 0.0
        from server.app.backends import make_backend
        from server.app.relocalizer import Relocalizer

        self.jobs = make_backend(self, config)  # the local pool, or the queue with `vantage serve --queue`
        self.relocalizer = Relocalizer()
        self.jobs.start()  # its supervisor also runs upkeep (session expiry)

    # ------------------------------------------------------------ upkeep

    def upkeep(self, force: bool = False) -> None:
        """Write sessions' last use and delete the ones unused for ``SESSION_TTL_S`` (called by the supervisor)."""
        ttl = float(self.config["SESSION_TTL_S"])
        interval = max(0.5, min(60.0, ttl / 4))
        if not force and time.monotonic() - self._upkept < interval:
            return
        self._upkept = time.monotonic()
        with self._live_lock:
            used = [(live.last_used, live.id) for live in self._live.values()]
        if used:
            with self.db.transaction() as conn:
                conn.executemany("UPDATE sessions SET last_used = MAX(COALESCE(last_used, 0), ?) WHERE id = ?", used)
        cutoff = time.time() - ttl
        stale = self.db.query(
            "SELECT id FROM sessions s WHERE COALESCE(last_used, created) < ? AND NOT EXISTS "
            "(SELECT 1 FROM jobs j WHERE j.session_id = s.id AND j.state IN ('queued','running'))",
            (cutoff,),
        )
        for row in stale:
            self.delete_session(row["id"], only_if_unused_since=cutoff)
            log.info("session %s expired (unused for %.0f s)", row["id"], ttl)

    def delete_session(self, session_id: str, only_if_unused_since: float | None = None) -> bool:
        """Remove a session, its rows and its files (cancelling its jobs first)."""
        for job in self.db.query(
            "SELECT id FROM jobs WHERE session_id = ? AND state IN ('queued','running')", (session_id,)
        ):
            self.jobs.cancel(job["id"])
        with self.db.transaction() as conn:
            if only_if_unused_since is None:
                deleted = conn.execute("DELETE FROM sessions WHERE id = ?", (session_id,)).rowcount
            else:  # expiry: not if a request used it meanwhile
                deleted = conn.execute(
                    "DELETE FROM sessions WHERE id = ? AND COALESCE(last_used, created) < ?",
                    (session_id, only_if_unused_since),
                ).rowcount
        if deleted:
            self.forget(session_id)
            self.storage.remove_tree(self.storage.session_dir(session_id))
        return bool(deleted)

    # ------------------------------------------------------------ live sessions

    def live(self, session_id: str) -> LiveSession | None:
        with self._live_lock:
            live = self._live.get(session_id)
        if live is not None:
            return live
        row = self.db.one("SELECT id, token_sha256 FROM sessions WHERE id = ?", (session_id,))
        if row is None:
            return None
        live = LiveSession(row["id"], row["token_sha256"], tokens=float(self.config["GUIDANCE_BURST"]))
        self.refresh(live)
        with self._live_lock:
            return self._live.setdefault(session_id, live)

    def forget(self, session_id: str) -> None:
        with self._live_lock:
            self._live.pop(session_id, None)

    def refresh(self, live: LiveSession) -> None:
        """Reload plan, coverage and the recommended pose from the database (after an upload, a delete, a job)."""
        from server.app import plans

        row = self.db.one("SELECT plan_json, coach_state, result_job FROM sessions WHERE id = ?", (live.id,))
        if row is None:
            return
        poses = [
            json.loads(r["meta_json"]).get("world_from_cam")
            for r in self.db.query("SELECT meta_json FROM views WHERE session_id = ? ORDER BY seq", (live.id,))
        ]
        plan = plans.plan_from_json(row["plan_json"]) if row["plan_json"] else None
        coverage = plans.coverage(plan, [p for p in poses if p is not None])
        registered = self.db.query(
            "SELECT id, scene_from_ar_json, registration_error_m FROM ar_sessions WHERE "
            "session_id = ? AND registered IS NOT NULL",
            (live.id,),
        )
        frames = {r["id"]: np.asarray(json.loads(r["scene_from_ar_json"]), dtype=np.float64) for r in registered}
        frame_errors = {r["id"]: r["registration_error_m"] for r in registered if r["registration_error_m"] is not None}
        best, kind, problem = None, "best", None
        if row["result_job"]:
            best, kind, problem = guidance_target(self.result_document(live.id, row["result_job"]))
        with live.lock:
            live.plan, live.coverage, live.best_world_from_cam = plan, coverage, best
            live.ar_frames, live.ar_frame_errors = frames, frame_errors
            live.target_kind, live.target_problem = kind, problem
            if live.coach is None and row["coach_state"] and live.phone is None:  # (not a taken-over phone's)
                live.coach = plans.coach_from_state(row["coach_state"], self.config)

    def refresh_id(self, session_id: str) -> None:
        with self._live_lock:
            live = self._live.get(session_id)
        if live is not None:
            self.refresh(live)

    def result_document(self, session_id: str, job_id: str) -> dict | None:
        path = self.storage.job_dir(session_id, job_id) / "result" / "result.json"
        try:
            return json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def close(self) -> None:
        self.jobs.shutdown()
        self.relocalizer.shutdown()
        self.db.close()


def ar_matrix(value) -> np.ndarray | None:
    """A 4x4 world_from_cam from 16 column-major numbers of a rigid pose; None when ``value`` is anything else."""
    if (
        not isinstance(value, list)
        or len(value) != 16
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
    ):
        return None
    M = np.asarray(value, dtype=np.float64).reshape(4, 4).T
    if not np.isfinite(M).all() or np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-3 or np.abs(M[:3, 3]).max() > 1e6:
        return None
    R = M[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0:
        return None
    return M


def guidance_target(result: dict | None) -> tuple[np.ndarray | None, str, str | None]:
    """Where final-mode guidance leads, from a result document: (4x4 world_from_cam or None, kind, problem).

    ``result["target"]["ar_world_from_cam"]`` when the result has a target (issue 13: with ``"decision":
    "keep_photo"`` it is the kept photo's pose, kind "photo"), else ``best.ar_world_from_cam`` (older results).
    A target whose pose is malformed falls back to ``best`` when the decision is a move (the target is the best
    move then); with keep_photo it is a problem, never a silent walk to the move the recommender advised against.
    """
    if not isinstance(result, dict):
        return None, "best", None
    best = result.get("best")
    if not isinstance(best, dict):
        best = {}
    best_ar = best.get("ar_world_from_cam")
    target = result.get("target")
    if not isinstance(target, dict):
        return ar_matrix(best_ar), "best", None
    keep = result.get("decision") == "keep_photo" or target.get("kind") == "photo"
    kind = "photo" if keep else "best"
    ar = target.get("ar_world_from_cam")
    if ar is None:
        return None, kind, None  # the scene is not in the phone's AR frame: no guidance, as for best
    M = ar_matrix(ar)
    if M is not None:
        return M, kind, None
    if not keep and ar_matrix(best_ar) is not None:
        return ar_matrix(best_ar), "best", None
    what = f"photo {target.get('name')}" if keep and isinstance(target.get("name"), str) else "target"
    return (
        None,
        kind,
        (
            f"the recommendation's {what} has a malformed pose (target.ar_world_from_cam must be 16 "
            f"numbers, column-major, of a rigid transform); run the recommendation again"
        ),
    )


def service() -> Vantage:
    return current_app.extensions["vantage"]


def authorize(session_id: str) -> LiveSession:
    """The session, if the request carries its token (401 without a token; 404 for any other token or id)."""
    header = request.headers.get("Authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise ApiError(
            401,
            "this route needs 'Authorization: Bearer <session token>'",
            headers={"WWW-Authenticate": 'Bearer realm="vantage"'},
        )
    if not is_id(session_id):
        raise ApiError(404, "no such session")
    live = service().live(session_id)
    digest = token_digest(token.strip())
    if live is None or not hmac.compare_digest(digest, live.token_sha256):
        raise ApiError(404, "no such session")
    live.last_used = time.time()
    return live


_SESSION_TABLES = {"jobs": "job", "views": "view"}  # table -> what a 404 calls its rows


def session_row(table: str, session_id: str, row_id: str):
    """A row of ``table`` that belongs to the session, or 404 (ids of other sessions look the same as unknown ids)."""
    what = _SESSION_TABLES[table]  # a fixed table name, never user input
    row = (
        service().db.one(f"SELECT * FROM {table} WHERE id = ? AND session_id = ?", (row_id, session_id))
        if is_id(row_id)
        else None
    )
    if row is None:
        raise ApiError(404, f"no such {what} in this session")
    return row
