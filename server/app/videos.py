"""A session's video (issue 16): one handheld clip, the recommendation's input instead of photos.

``PUT /sessions/<id>/video`` takes the file itself as the body (``Content-Type: video/mp4``, ``video/quicktime`` or
``video/webm``), up to ``MAX_VIDEO_BYTES`` (``vantage serve --max-video-mb``, default 300 MB; the front end lets only
this route's bodies grow past the image limit). The body goes to a temp file in the session folder in 1 MiB chunks,
never into memory; the container is taken from the file's first bytes, not from the client's word; a child process
decodes its first frames (a decoder crash or hang on a hostile file must not take the server with it). Only a video
that passed all of that is renamed into place and recorded; until then the session keeps what it had (its views,
results and earlier video), and a refused upload leaves no file behind.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

from flask import Blueprint, current_app, jsonify, request
from werkzeug.exceptions import RequestEntityTooLarge

from server.app.core import authorize, service
from server.app.errors import ApiError
from server.app.sessions import video_state
from server.app.storage import new_id, write_temp
from server.app.views import ensure_room, session_gone

bp = Blueprint("videos", __name__, url_prefix="/api/v1")
log = logging.getLogger("vantage.server")

VIDEO_TYPES = ("video/mp4", "video/quicktime", "video/webm")
CHUNK = 1 << 20
MIN_VIDEO_FRAMES = 8  # FrameChoiceConfig.min_frames: fewer leave no parallax to choose frames by
FACTS = ("width", "height", "fps", "frame_count", "duration_s", "rotation_deg", "codec")
WRONG_TYPE = (
    "send the video file itself as the request body with 'Content-Type: video/mp4', 'video/quicktime' or "
    "'video/webm' (not multipart/form-data)"
)
NOT_A_VIDEO = (
    "the body is not an MP4, MOV or WebM video (its first bytes are no such container's); send the video "
    "file itself, as the phone saved it"
)
SHOOT = "sweep the phone slowly and steadily past the subject for 10-30 s"


def too_large(limit: int, length: int | None = None) -> ApiError:
    size = f" ({length} bytes)" if length is not None else ""
    return ApiError(
        413,
        f"video: larger{size} than this server's limit of {limit} bytes ({limit / 2**20:.4g} MB); "
        f"trim or re-encode it (a 20-30 s 1080p sweep is 40-80 MB), or start the server with a "
        f"larger --max-video-mb",
    )


def container_of(head: bytes) -> str | None:
    """mp4, mov, webm (EBML: WebM, or Matroska: mkv) or None, from a file's first bytes."""
    if head[4:8] == b"ftyp":
        return "mov" if head[8:12] == b"qt  " else "mp4"
    if head[4:8] in (b"moov", b"mdat", b"wide", b"free", b"skip"):  # a QuickTime file from before ftyp
        return "mov"
    if head[:4] == b"\x1a\x45\xdf\xa3":
        return "webm" if b"webm" in head[:64] else "mkv"
    return None


def _body(limit: int):
    """The request body in chunks; past ``limit`` a 413 (the front end and waitress stop it earlier)."""
    stream, total = request.stream, 0
    while True:
        try:
            chunk = stream.read(CHUNK)
        except RequestEntityTooLarge:
            raise too_large(limit) from None
        if not chunk:
            return
        total += len(chunk)
        if total > limit:
            raise too_large(limit)
        yield chunk


def check_video(path: Path) -> dict:
    """The video's facts (size, frame rate, frame count, duration, rotation, codec) from a child process that
    decodes its first frames; 400 with what to do when it cannot be used."""
    cfg = current_app.config
    timeout = float(cfg["VIDEO_CHECK_TIMEOUT_S"])
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    try:
        done = subprocess.run(
            [sys.executable, "-m", "server.pipeline.video", "check", str(path), str(MIN_VIDEO_FRAMES)],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=timeout,
            env=env,
        )
    except subprocess.TimeoutExpired:
        raise ApiError(
            400,
            f"video: its first frames could not be decoded within {timeout:g} s; re-encode it as "
            f"H.264 MP4 (any phone's default) and upload it again",
            code="invalid_video",
        ) from None
    try:
        facts = json.loads(done.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        log.warning("video check exited with %s: %s", done.returncode, done.stderr[-2000:])
        facts = {"ok": False, "problem": "undecodable", "frames": 0}
    if facts.get("problem") == "too_short":
        raise ApiError(
            400,
            f"video: only {facts.get('frames', 0)} decodable frame(s); at least {MIN_VIDEO_FRAMES} "
            f"are needed to choose frames with parallax from: {SHOOT}",
            code="invalid_video",
        )
    if not facts.get("ok"):
        raise ApiError(
            400,
            "video: it cannot be decoded (no frame could be read: the file may be incomplete, or in "
            "a codec this server lacks); check that it plays, or re-encode it as H.264 MP4",
            code="invalid_video",
        )
    return {k: facts[k] for k in FACTS}


@bp.put("/sessions/<session_id>/video")
def upload_video(session_id: str):
    authorize(session_id)
    v = service()
    limit = int(current_app.config["MAX_VIDEO_BYTES"])
    if request.mimetype not in VIDEO_TYPES:
        raise ApiError(415, WRONG_TYPE, code="unsupported_media_type")
    length = request.content_length
    if length is not None and length > limit:
        raise too_large(limit, length)
    request.max_content_length = limit  # this route's own limit (the app-wide one is an image's)
    ensure_room(v, length if length is not None else limit)
    folder = v.storage.session_dir(session_id)
    try:
        tmp, size, sha256 = write_temp(folder, _body(limit), prefix=".video-")
    except FileNotFoundError:  # a delete removed the folder while the body came in?
        if v.db.one("SELECT 1 FROM sessions WHERE id = ?", (session_id,)) is not None:
            raise
        raise session_gone(v, session_id) from None
    file_rel, written, old = None, False, None
    try:
        try:
            with open(tmp, "rb") as f:
                head = f.read(64)
        except FileNotFoundError:  # the session was deleted (its folder with this file) as the body came in
            raise session_gone(v, session_id) from None
        if not head:
            raise ApiError(
                400, "video: the body is empty; send the video file itself as the body", code="invalid_video"
            )
        container = container_of(head)
        if container is None:
            raise ApiError(400, f"video: {NOT_A_VIDEO}", code="invalid_video")
        facts = check_video(tmp)
        file_rel = f"video-{new_id()}.{container}"
        record = {
            "file": file_rel,
            "bytes": size,
            "sha256": sha256,
            "created": time.time(),
            "container": container,
            "content_type": request.mimetype,
            **facts,
        }
        try:
            os.replace(tmp, v.storage.file(session_id, file_rel))
        except FileNotFoundError:  # ... or while it was checked
            raise session_gone(v, session_id) from None
        with v.db.transaction() as conn:
            row = conn.execute("SELECT video_json FROM sessions WHERE id = ?", (session_id,)).fetchone()
            if row is None:
                raise session_gone(v, session_id)
            old = json.loads(row[0]) if row[0] else None
            conn.execute("UPDATE sessions SET video_json = ? WHERE id = ?", (json.dumps(record), session_id))
            written = True
    finally:
        if not written:
            tmp.unlink(missing_ok=True)
            if file_rel is not None:
                v.storage.remove_file(session_id, file_rel)
            if v.db.one("SELECT 1 FROM sessions WHERE id = ?", (session_id,)) is None:
                v.storage.remove_tree(folder)
    v.storage.count(size - (old["bytes"] if old else 0))
    if old:
        v.storage.remove_file(session_id, old["file"])
    views = v.db.first("SELECT COUNT(*) AS n FROM views WHERE session_id = ?", (session_id,))["n"]
    note = None
    if views:
        note = (
            f'the session also has {views} photo(s): start the recommendation with {{"input": "video"}} or '
            f'{{"input": "views"}} to say which it uses'
        )
    body = {"video": video_state(record), "replaced": old is not None, "view_count": views, "note": note}
    return jsonify(body), (200 if old else 201)


@bp.delete("/sessions/<session_id>/video")
def delete_video(session_id: str):
    authorize(session_id)
    v = service()
    with v.db.transaction() as conn:
        row = conn.execute("SELECT video_json FROM sessions WHERE id = ?", (session_id,)).fetchone()
        if row is None or not row[0]:
            raise ApiError(404, "this session has no video")
        conn.execute("UPDATE sessions SET video_json = NULL WHERE id = ?", (session_id,))
    record = json.loads(row[0])
    v.storage.remove_file(session_id, record["file"])  # a job that uses it holds its own link to the file
    v.storage.count(-int(record.get("bytes", 0)))
    return jsonify({"deleted": "video"})
