"""API errors: every failure is ``{"error": {"code", "message"}}`` with the matching HTTP status."""

from __future__ import annotations

import errno
import logging
import sqlite3

from flask import Flask, jsonify, request
from werkzeug.exceptions import HTTPException

from server.errors import VantageError

log = logging.getLogger("vantage.server")

CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    409: "conflict",
    411: "length_required",
    413: "too_large",
    415: "unsupported_media_type",
    429: "rate_limited",
    431: "headers_too_large",
    500: "internal_error",
    503: "unavailable",
    507: "insufficient_storage",
}
FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT}
FULL_MESSAGE = (
    "the server's disk is full, so nothing new can be stored (what is stored is kept): free space on "
    "the server's disk or delete old sessions, then try again"
)


def storage_full() -> "ApiError":
    return ApiError(507, FULL_MESSAGE, code="insufficient_storage")


class QueueUnreachable(RuntimeError):
    """The queue backend cannot reach Redis now (the API answers 503 ``queue_unreachable``)."""


class ApiError(Exception):
    """Raised by a handler; turned into the JSON error body."""

    def __init__(self, status: int, message: str, code: str | None = None, headers: dict | None = None):
        super().__init__(message)
        self.status = status
        self.code = code or CODES.get(status, "error")
        self.message = message
        self.headers = headers or {}


def error_response(status: int, code: str, message: str, headers: dict | None = None):
    response = jsonify({"error": {"code": code, "message": message}})
    response.status_code = status
    for key, value in (headers or {}).items():
        response.headers[key] = value
    return response


def register(app: Flask) -> None:
    @app.errorhandler(ApiError)
    def _api_error(exc: ApiError):
        return error_response(exc.status, exc.code, exc.message, exc.headers)

    @app.errorhandler(VantageError)
    def _vantage_error(exc: VantageError):
        return error_response(400, "bad_request", str(exc))

    @app.errorhandler(HTTPException)
    def _http_error(exc: HTTPException):
        status = exc.code or 500
        message = exc.description or exc.name
        if status == 413 and request.path.endswith("/video"):
            message = f"the request is too large (at most {app.config['MAX_VIDEO_BYTES']} bytes per video)"
        elif status == 413:
            message = f"the request is too large (at most {app.config['MAX_IMAGE_BYTES']} bytes per image)"
        headers = {k: v for k, v in exc.get_headers() if k in ("Allow", "Retry-After", "WWW-Authenticate")}
        return error_response(status, CODES.get(status, "error"), message, headers)

    @app.errorhandler(OSError)
    def _os_error(exc: OSError):
        if exc.errno in FULL_ERRNOS:
            log.warning("no space left on %s %s: %s", request.method, request.path, exc)
            return error_response(507, "insufficient_storage", FULL_MESSAGE)
        return _unexpected(exc)

    @app.errorhandler(sqlite3.OperationalError)
    def _db_error(exc: sqlite3.OperationalError):
        text = str(exc)
        if "full" in text:  # SQLITE_FULL: the disk the database lives on
            return error_response(507, "insufficient_storage", FULL_MESSAGE)
        if "locked" in text or "busy" in text:  # another process holds the database: worth a retry
            log.warning("database busy on %s %s: %s", request.method, request.path, exc)
            return error_response(
                503, "unavailable", "the server's database is busy; try again shortly", {"Retry-After": "2"}
            )
        return _unexpected(exc)

    @app.errorhandler(Exception)
    def _unexpected(exc: Exception):
        log.exception("unexpected error on %s %s", request.method, request.path)
        return error_response(500, "internal_error", "the server failed to handle this request; see its log")
