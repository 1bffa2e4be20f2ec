"""The Vantage web server: a Flask application factory with one blueprint per area.

``create_app(config)`` -> Flask app; the JSON API lives under ``/api/v1`` (OpenAPI document at
``/api/v1/openapi.json``), the dashboard at ``/``, the phone client at ``/client/``.
"""

from __future__ import annotations

import atexit
import logging
import os
import time
from pathlib import Path

from flask import Flask, g, request

from server.app.version import API_VERSION as API_VERSION

DEFAULTS = {
    "DATA_DIR": None,  # folder for the database, uploads, results and TLS files
    "MAX_IMAGE_BYTES": 25 * 1024 * 1024,
    "MAX_VIDEO_BYTES": 300 * 1024 * 1024,  # PUT .../video only (vantage serve --max-video-mb)
    "VIDEO_CHECK_TIMEOUT_S": 20.0,  # the child that decodes an uploaded video's first frames (it holds a thread)
    "MAX_VIEWS": 200,
    "MAX_PIXELS": 40_000_000,
    "GUIDANCE_HZ": 60.0,
    "GUIDANCE_BURST": 30.0,
    "JOB_WORKERS": 1,
    "JOB_NICE": 19,  # batch priority: the pipeline gets idle CPU, the phones get their replies
    "JOB_THREADS": None,
    "CANCEL_GRACE_S": 10.0,
    "RECOMMEND_FUNCTION": "server.pipeline.recommend:run_recommendation",
    "RECOMMEND_OPTIONS": {"show_progress": False},  # job options for run_recommendation (options.OPTIONS)
    "COACH_OPTIONS": {},
    "PUBLIC_URL": None,  # base URL the phone reaches (pairing links); default: the request's host
    "CLIENT_DIR": None,  # the phone client's folder; default: android_client/ of the checkout
    "CA_CERT": None,  # served at /ca.crt when set
    # limits for clients without a token (docs/server.md, "Limits")
    "SESSIONS_PER_MINUTE": 30,  # POST /sessions per client address (30 phones behind one NAT fit)
    "MAX_QUEUED_JOBS": 16,  # jobs waiting for a runner, all sessions together -> 503 beyond
    "SESSION_TTL_S": 7 * 86400,  # a session unused this long is deleted
    "QUOTA_GB": None,  # most the data folder may hold (None: no fixed cap) ...
    "MIN_FREE_FRACTION": 0.10,  # ... and it never fills its disk beyond 90%
    "WATCHDOG_S": 1.0,  # how often the job supervisor looks for dead runners and orphaned jobs
    "QUEUE_URL": None,  # redis://... : jobs go to `vantage worker`s through the queue (server.app.backends)
    "QUEUE_POLL_S": 0.5,  # how often the queue backend mirrors the jobs' progress from Redis into the jobs table
}

# the dashboard and the phone client load only their own files; tokens in their storage stay with them
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; "
    "connect-src 'self'; script-src 'self'; style-src 'self'; object-src 'none'; "
    "base-uri 'none'; form-action 'self'; frame-ancestors 'self'"
)
HSTS = "max-age=31536000"


def _is_localhost(host: str) -> bool:
    """HSTS is left off for localhost: it would stick to the name and break `--http` on it later (adb reverse).
    (Browsers ignore HSTS from an IP address anyway, so sending it there is harmless.)"""
    name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
    return name == "localhost" or name.endswith(".localhost")


def default_data_dir() -> Path:
    return Path(os.environ.get("VANTAGE_DATA") or Path.home() / ".local" / "share" / "vantage")


def create_app(config: dict | None = None) -> Flask:
    """A Flask app for ``config`` (keys as in ``DEFAULTS``); opens (or creates) the data dir's database."""
    from server.app import (
        ar_sessions,
        dashboard,
        errors,
        guidance_api,
        jobs_api,
        openapi,
        phones,
        sessions,
        subject_marks,
        videos,
        views,
    )
    from server.app.core import Vantage

    app = Flask(__name__, static_folder="static", template_folder="templates")
    app.config.update(DEFAULTS)
    app.config.update(config or {})
    app.config["DATA_DIR"] = Path(app.config["DATA_DIR"] or default_data_dir()).resolve()
    from server.pipeline.options import SERVER, job_options

    job_options(app.config["RECOMMEND_OPTIONS"], SERVER)  # an unknown or bad job option fails at start, naming it
    # the whole request may hold one image plus its metadata; anything larger is a 413 before it is read (the
    # video route alone sets its own, larger limit on its request)
    app.config["MAX_CONTENT_LENGTH"] = int(app.config["MAX_IMAGE_BYTES"]) + 1024 * 1024
    app.config["MAX_FORM_MEMORY_SIZE"] = 1024 * 1024
    app.json.sort_keys = False  # type: ignore[attr-defined]  # (the default provider has it)
    errors.register(app)
    for module in (
        sessions,
        subject_marks,
        views,
        videos,
        jobs_api,
        guidance_api,
        ar_sessions,
        phones,
        openapi,
        dashboard,
    ):
        app.register_blueprint(module.bp)

    security = [
        ("X-Content-Type-Options", "nosniff"),
        ("Referrer-Policy", "no-referrer"),
        ("X-Frame-Options", "SAMEORIGIN"),
    ]

    @app.before_request
    def _started():
        g.started = time.perf_counter()

    @app.after_request
    def _headers(response):
        headers = response.headers
        if "started" in g:  # how long the app itself took (the rest of a client's wait is network and queueing)
            headers["Server-Timing"] = f"app;dur={(time.perf_counter() - g.started) * 1000:.2f}"
        headers.extend(security)  # no handler sets these, so appending is enough (and cheap on the hot path)
        if "Authorization" in request.headers:  # what a token opens is nobody else's to cache
            headers["Cache-Control"] = "private, no-store"
            headers.pop("Expires", None)
        elif response.mimetype == "application/json" and "Cache-Control" not in headers:
            headers["Cache-Control"] = "no-store"
        if response.mimetype in ("text/html", "text/javascript") and "Content-Security-Policy" not in headers:
            headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
        if request.is_secure and not _is_localhost(request.host):
            headers["Strict-Transport-Security"] = HSTS
        return response

    vantage = Vantage(app.config)
    app.extensions["vantage"] = vantage
    atexit.register(vantage.close)
    logging.getLogger("vantage").setLevel(logging.INFO)
    return app
