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

from flask import Flask, g

API_VERSION = "1.0.0"

DEFAULTS = {
    "DATA_DIR": None,  # folder for the database, uploads, results and TLS files
    "MAX_IMAGE_BYTES": 25 * 1024 * 1024,
    "MAX_VIEWS": 200,
    "MAX_PIXELS": 40_000_000,
    "GUIDANCE_HZ": 60.0,
    "GUIDANCE_BURST": 30.0,
    "JOB_WORKERS": 1,
    "JOB_NICE": 19,  # batch priority: the pipeline gets idle CPU, the phones get their replies
    "JOB_THREADS": None,
    "CANCEL_GRACE_S": 10.0,
    "RECOMMEND_FUNCTION": "server.pipeline.recommend:run_recommendation",
    "RECOMMEND_OPTIONS": {"show_progress": False},  # extra keyword arguments for run_recommendation
    "COACH_OPTIONS": {},
    "PUBLIC_URL": None,  # base URL the phone reaches (pairing links); default: the request's host
    "CLIENT_DIR": None,  # the phone client's folder; default: android_client/ of the checkout
    "CA_CERT": None,  # served at /ca.crt when set
}


def default_data_dir() -> Path:
    return Path(os.environ.get("VANTAGE_DATA") or Path.home() / ".local" / "share" / "vantage")


def create_app(config: dict | None = None) -> Flask:
    """A Flask app for ``config`` (keys as in ``DEFAULTS``); opens (or creates) the data dir's database."""
    from server.app import ar_sessions, dashboard, errors, guidance_api, jobs_api, openapi, phones, sessions, views
    from server.app.core import Vantage

    app = Flask(__name__, static_folder="static", template_folder="templates")
    app.config.update(DEFAULTS)
    app.config.update(config or {})
    app.config["DATA_DIR"] = Path(app.config["DATA_DIR"] or default_data_dir()).resolve()
    # the whole request may hold one image plus its metadata; anything larger is a 413 before it is read
    app.config["MAX_CONTENT_LENGTH"] = int(app.config["MAX_IMAGE_BYTES"]) + 1024 * 1024
    app.config["MAX_FORM_MEMORY_SIZE"] = 1024 * 1024
    app.json.sort_keys = False
    errors.register(app)
    for module in (sessions, views, jobs_api, guidance_api, ar_sessions, phones, openapi, dashboard):
        app.register_blueprint(module.bp)

    security = [("X-Content-Type-Options", "nosniff"), ("Referrer-Policy", "no-referrer"),
                ("X-Frame-Options", "SAMEORIGIN")]

    @app.before_request
    def _started():
        g.started = time.perf_counter()

    @app.after_request
    def _headers(response):
        headers = response.headers
        if "started" in g:  # how long the app itself took (the rest of a client's wait is network and queueing)
            headers["Server-Timing"] = f"app;dur={(time.perf_counter() - g.started) * 1000:.2f}"
        headers.extend(security)  # no handler sets these, so appending is enough (and cheap on the hot path)
        if response.mimetype == "application/json" and "Cache-Control" not in headers:
            headers["Cache-Control"] = "no-store"
        return response

    vantage = Vantage(app.config)
    app.extensions["vantage"] = vantage
    atexit.register(vantage.close)
    logging.getLogger("vantage").setLevel(logging.INFO)
    return app
