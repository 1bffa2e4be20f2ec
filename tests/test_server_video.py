"""Issue 16: a video uploaded to a session (PUT /api/v1/sessions/<id>/video) and the recommendation run on it.

Real Flask app (test client) or a real `vantage serve` (front end + waitress), real SQLite, real synthetic videos
made by the project's own fixture code (server/pipeline/synthetic_video.py), the real pipeline in the job's worker.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import socket
import sqlite3
import struct
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from recommend_fixtures import build_thirds_model
from server.app import create_app
from server.app.simphone import jpeg_bytes, multipart, noise_image
from server.pipeline.synthetic_video import make_handheld_video

FAST = {"planes": 6, "scoring_width": 64, "refine_budget": 8, "top_k": 3, "show_progress": False}
MP4 = {"Content-Type": "video/mp4"}


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """The videos: a sweep that poses reliably (30 frames, 13 chosen), a second one (another seed), a clip too
    short to choose frames from, a low-resolution sweep whose model is unreliable (too few points per view), and
    a WebM (VP8, what a browser's MediaRecorder writes)."""
    root = tmp_path_factory.mktemp("clips")
    make_handheld_video(root / "sweep.mp4", seed=0, frames=30)
    make_handheld_video(root / "other.mp4", seed=1, frames=12)
    make_handheld_video(root / "short.mp4", seed=0, frames=6)
    make_handheld_video(root / "lowres.mp4", seed=0, frames=40, width=128, height=96)
    writer = cv2.VideoWriter(str(root / "clip.webm"), cv2.VideoWriter_fourcc(*"VP80"), 10, (96, 64))
    if writer.isOpened():
        rng = np.random.default_rng(0)
        for _ in range(12):
            writer.write(rng.integers(0, 255, (64, 96, 3), dtype=np.uint8))
    writer.release()
    return {p.stem: p.read_bytes() for p in root.iterdir()}


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return str(build_thirds_model(tmp_path_factory.mktemp("model") / "thirds.onnx"))


@pytest.fixture
def app(tmp_path):
    app = create_app({"DATA_DIR": tmp_path / "data", "RECOMMEND_FUNCTION": "vantage_no_pipeline:run"})
    yield app
    app.extensions["vantage"].close()


def new_session(client):
    s = client.post("/api/v1/sessions", json={"n_views": 4}).get_json()
    return s, {"Authorization": f"Bearer {s['token']}"}


def put_video(client, s, auth, data, headers=MP4, **kw):
    return client.put(f"/api/v1/sessions/{s['id']}/video", data=data, headers={**auth, **headers}, **kw)


def session_files(app, s) -> list[str]:
    folder = app.extensions["vantage"].storage.session_dir(s["id"])
    return sorted(p.name for p in folder.iterdir() if p.is_file())


def error_of(r, status: int, code: str | None = None) -> str:
    assert r.status_code == status, (r.status_code, r.get_data(as_text=True)[:300])
    doc = r.get_json()
    assert set(doc) == {"error"} and set(doc["error"]) == {"code", "message"}, doc
    assert code is None or doc["error"]["code"] == code, doc
    assert "Traceback" not in doc["error"]["message"] and "/" + "tmp" not in doc["error"]["message"]
    return doc["error"]["message"]


def wait_job(client, s, auth, job_id, until=("done", "failed", "cancelled"), timeout=240):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/api/v1/sessions/{s['id']}/jobs/{job_id}", headers=auth).get_json()
        if job["state"] in until or job["stage"] in until:
            return job
        time.sleep(0.2)
    raise AssertionError(f"job still {job['state']} ({job['stage']}) after {timeout} s")


def padded_mp4(data: bytes, total: int) -> bytes:
    """A valid MP4 of ``total`` bytes: the clip plus a top-level 'free' box (which every demuxer skips)."""
    pad = total - len(data)
    return data + struct.pack(">I", pad) + b"free" + bytes(pad - 8)


# ---------------------------------------------------------------- the upload (test client)


def test_upload_stores_the_video_and_the_session_says_so(app, clips):
    client = app.test_client()
    s, auth = new_session(client)
    r = put_video(client, s, auth, clips["sweep"])
    assert r.status_code == 201, r.get_json()
    body = r.get_json()
    assert body["replaced"] is False and body["view_count"] == 0 and body["note"] is None
    state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()
    video = state["video"]
    assert video == body["video"]
    assert video["bytes"] == len(clips["sweep"]) and video["sha256"] == hashlib.sha256(clips["sweep"]).hexdigest()
    assert (video["width"], video["height"], video["frame_count"], video["fps"]) == (320, 240, 30, 15.0)
    assert video["duration_s"] == pytest.approx(2.0) and video["container"] == "mp4"
    assert state["limits"]["max_video_bytes"] == 300 * 1024 * 1024
    files = session_files(app, s)
    assert len(files) == 1 and files[0].startswith("video-") and files[0].endswith(".mp4")  # no temp file left
    folder = app.extensions["vantage"].storage.session_dir(s["id"])
    assert (folder / files[0]).read_bytes() == clips["sweep"]


def test_webm_is_taken_by_its_content(app, clips):
    if "clip" not in clips or not clips["clip"]:
        pytest.skip("this OpenCV build cannot write VP8")
    client = app.test_client()
    s, auth = new_session(client)
    r = put_video(client, s, auth, clips["clip"], headers={"Content-Type": "video/webm"})
    assert r.status_code == 201, r.get_json()
    assert r.get_json()["video"]["container"] == "webm" and r.get_json()["video"]["codec"] == "VP80"
    assert session_files(app, s)[0].endswith(".webm")


def test_bad_uploads_are_4xx_saying_what_to_do_and_change_nothing(app, clips):
    """Each refusal is a JSON error naming what to do; the stored video, the views and the files stay as they were."""
    client = app.test_client()
    s, auth = new_session(client)
    assert put_video(client, s, auth, clips["sweep"]).status_code == 201
    view = client.post(
        f"/api/v1/sessions/{s['id']}/views",
        headers=auth,
        data=multipart(jpeg_bytes(noise_image()), {"width": 64, "height": 48}),
    )
    assert view.status_code == 201
    before = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()
    files = session_files(app, s)

    not_a_video = put_video(client, s, auth, b"hello, not a video " * 100)
    assert "MP4, MOV or WebM" in error_of(not_a_video, 400, "invalid_video")
    truncated = clips["sweep"][: len(clips["sweep"]) // 2]  # mp4v keeps its index at the end: nothing decodes
    assert "cannot be decoded" in error_of(put_video(client, s, auth, truncated), 400, "invalid_video")
    message = error_of(put_video(client, s, auth, clips["short"]), 400, "invalid_video")
    assert "only" in message and "sweep the phone slowly" in message
    assert "empty" in error_of(put_video(client, s, auth, b""), 400, "invalid_video")
    for headers in ({"Content-Type": "image/jpeg"}, {}):
        assert "Content-Type: video/mp4" in error_of(put_video(client, s, auth, clips["sweep"], headers=headers), 415)
    form = client.put(
        f"/api/v1/sessions/{s['id']}/video", headers=auth, data={"video": (io.BytesIO(clips["sweep"]), "v.mp4")}
    )
    assert "not multipart" in error_of(form, 415)
    assert error_of(client.put(f"/api/v1/sessions/{s['id']}/video", data=clips["sweep"], headers=MP4), 401)

    after = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()
    assert after["video"] == before["video"] and after["views"] == before["views"]
    assert session_files(app, s) == files


def test_a_second_upload_replaces_the_first_atomically(app, clips):
    client = app.test_client()
    s, auth = new_session(client)
    first = put_video(client, s, auth, clips["sweep"]).get_json()["video"]
    [old_file] = session_files(app, s)
    r = put_video(client, s, auth, clips["other"])
    assert r.status_code == 200 and r.get_json()["replaced"] is True
    video = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()["video"]
    assert video["sha256"] == hashlib.sha256(clips["other"]).hexdigest() != first["sha256"]
    [new_file] = session_files(app, s)
    assert new_file != old_file  # the new file was renamed into place under a new name, the old one then removed
    assert client.delete(f"/api/v1/sessions/{s['id']}/video", headers=auth).get_json() == {"deleted": "video"}
    assert client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()["video"] is None
    assert session_files(app, s) == []
    error_of(client.delete(f"/api/v1/sessions/{s['id']}/video", headers=auth), 404)


def test_over_the_limit_is_413_and_leaves_nothing(tmp_path, clips):
    """The limit is the video's own (MAX_VIDEO_BYTES, not the image limit): by Content-Length before a byte is
    read, and while streaming a body of unknown length (chunked, as waitress hands it on)."""
    limit = 2 << 20
    app = create_app({"DATA_DIR": tmp_path / "data", "MAX_VIDEO_BYTES": limit, "MAX_IMAGE_BYTES": 1000})
    try:
        client = app.test_client()
        s, auth = new_session(client)
        over = padded_mp4(clips["sweep"], limit + 1)
        message = error_of(put_video(client, s, auth, over), 413, "too_large")
        assert f"limit of {limit} bytes" in message and "--max-video-mb" in message
        streamed = client.put(
            f"/api/v1/sessions/{s['id']}/video",
            headers={**auth, **MP4},
            input_stream=io.BytesIO(over),
            environ_overrides={"wsgi.input_terminated": True},
        )  # no Content-Length
        assert "--max-video-mb" in error_of(streamed, 413, "too_large")
        assert session_files(app, s) == []
        # under the video limit, above the app-wide one (an image and its form: 1 MiB + 1000 bytes): stored
        under = padded_mp4(clips["other"], (3 << 20) // 2)
        r = put_video(client, s, auth, under)
        assert r.status_code == 201 and r.get_json()["video"]["bytes"] == len(under), r.get_json()
    finally:
        app.extensions["vantage"].close()


class _DeletedMidway:
    """A request body whose session is deleted (as DELETE /sessions/<id> does) once the upload has begun."""

    def __init__(self, data: bytes, delete):
        self.data, self.delete = io.BytesIO(data), delete

    def read(self, n=-1):
        if self.delete is not None and self.data.tell() > 0:
            self.delete, delete = None, self.delete
            delete()
        return self.data.read(n)

    def tell(self):
        return self.data.tell()

    def seek(self, *args):
        return self.data.seek(*args)


def test_a_session_deleted_during_its_upload_is_404_and_leaves_no_folder(app, clips):
    client = app.test_client()
    s, auth = new_session(client)
    v = app.extensions["vantage"]
    body = _DeletedMidway(padded_mp4(clips["sweep"], 3 << 20), lambda: v.delete_session(s["id"]))
    r = client.put(
        f"/api/v1/sessions/{s['id']}/video", headers={**auth, **MP4}, input_stream=body, content_length=3 << 20
    )
    error_of(r, 404)
    assert not v.storage.session_dir(s["id"]).exists()


def test_restart_keeps_the_video_and_removes_what_interrupted_uploads_left(tmp_path, clips):
    app = create_app({"DATA_DIR": tmp_path / "data"})
    client = app.test_client()
    s, auth = new_session(client)
    put_video(client, s, auth, clips["sweep"])
    folder = app.extensions["vantage"].storage.session_dir(s["id"])
    [kept] = session_files(app, s)
    app.extensions["vantage"].close()
    (folder / ".video-interrupted.tmp").write_bytes(b"partial")
    (folder / ("video-" + "0" * 32 + ".mp4")).write_bytes(b"renamed, never recorded")
    app = create_app({"DATA_DIR": tmp_path / "data"})
    try:
        assert session_files(app, s) == [kept]
        assert app.test_client().get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()["video"]["bytes"] == len(
            clips["sweep"]
        )
    finally:
        app.extensions["vantage"].close()


def test_a_database_from_before_videos_is_upgraded(tmp_path):
    app = create_app({"DATA_DIR": tmp_path / "data"})
    client = app.test_client()
    s, auth = new_session(client)
    app.extensions["vantage"].close()
    with sqlite3.connect(tmp_path / "data" / "vantage.sqlite3") as conn:
        conn.execute("ALTER TABLE sessions DROP COLUMN video_json")
        conn.execute("ALTER TABLE jobs DROP COLUMN input")
    app = create_app({"DATA_DIR": tmp_path / "data"})
    try:
        assert app.test_client().get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()["video"] is None
    finally:
        app.extensions["vantage"].close()


# ---------------------------------------------------------------- which input a job runs on


def test_photos_and_a_video_need_a_choice(app, clips):
    client = app.test_client()
    s, auth = new_session(client)
    start = f"/api/v1/sessions/{s['id']}/recommendation"
    assert "upload a video" in error_of(client.post(start, headers=auth), 409, "no_views")
    error_of(client.post(start, headers=auth, json={"input": "video"}), 409, "no_video")
    assert (
        client.post(
            f"/api/v1/sessions/{s['id']}/views",
            headers=auth,
            data=multipart(jpeg_bytes(noise_image()), {"width": 64, "height": 48}),
        ).status_code
        == 201
    )
    note = put_video(client, s, auth, clips["sweep"]).get_json()["note"]
    assert '{"input": "video"}' in note and '{"input": "views"}' in note
    message = error_of(client.post(start, headers=auth, json={}), 409, "input_ambiguous")
    assert "1 photo(s) and a video" in message and '{"input": "video"}' in message
    error_of(client.post(start, headers=auth, json={"input": "both"}), 400, "invalid_input")
    error_of(
        client.post(start, headers=auth, json={"input": "video", "accept_unreliable_poses": "yes"}),
        400,
        "invalid_accept_unreliable_poses",
    )
    for choice in ("video", "views"):
        r = client.post(start, headers=auth, json={"input": choice})
        assert r.status_code == 202 and r.get_json()["job"]["input"] == choice
        job = wait_job(client, s, auth, r.get_json()["job_id"], timeout=60)  # (no pipeline here: fails at once)
        assert job["input"] == choice
        folder = app.extensions["vantage"].storage.job_dir(s["id"], job["id"]) / "input"
        assert (folder / "images").is_dir() == (choice == "views")  # (a video's link goes when its job ends)
        assert not list(folder.glob("video.*"))
    state = client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()
    assert state["view_count"] == 1 and state["video"] is not None  # neither input was dropped


# ---------------------------------------------------------------- jobs on a video (the real pipeline)


def test_a_job_on_the_video_gives_a_result(tmp_path, clips, model):
    """The same path as `vantage recommend VIDEO`: frames chosen, SfM (sequential), the quality checks, a result."""
    app = create_app({"DATA_DIR": tmp_path / "data", "RECOMMEND_OPTIONS": {**FAST, "aesthetic_model": model}})
    try:
        client = app.test_client()
        s, auth = new_session(client)
        assert put_video(client, s, auth, clips["sweep"]).status_code == 201
        r = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth)
        assert r.status_code == 202 and r.get_json()["job"]["input"] == "video"
        job = wait_job(client, s, auth, r.get_json()["job_id"])
        assert job["state"] == "done", job
        result = client.get(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()
        assert result["format"].startswith("vantage.result/") and result["best"]["overall"] is not None
        assert client.get(f"/api/v1/sessions/{s['id']}/recommendation/heatmap.png", headers=auth).status_code == 200
        poses = app.extensions["vantage"].storage.session_dir(s["id"]) / "cache" / "poses" / "scene.json"
        scene = json.loads(poses.read_text())
        assert scene["poses_quality"]["reliable"] is True
        assert len(scene["images"]) == len(scene["video"]["chosen"]) >= 6  # chosen frames, all posed
        assert str(tmp_path) not in json.dumps(result)
    finally:
        app.extensions["vantage"].close()


def test_an_unreliable_model_fails_the_job_with_the_clis_message(tmp_path, clips, model, capsys, monkeypatch):
    """The low-resolution sweep registers, but each view sees a handful of points: `vantage recommend` exits 3 with
    one line, and the job fails with that same line (the same words; pycolmap's threads may make its model see 9
    or 11 points, so the numbers are compared with the job's own model), which GET session (what the dashboard
    shows) carries; accept_unreliable_poses takes the job past the check."""
    import re

    from server.cli import main
    from server.pipeline.sfm_quality import refusal_message

    video = tmp_path / "lowres.mp4"
    video.write_bytes(clips["lowres"])
    monkeypatch.setenv("VANTAGE_CACHE_DIR", str(tmp_path / "cli-cache"))
    code = main(["recommend", str(video), "-o", str(tmp_path / "out"), "--aesthetic-model", model, "--quiet"])
    [line] = [x for x in capsys.readouterr().err.splitlines() if x.startswith("vantage recommend: error: ")]
    assert code == 3
    cli_message = line[len("vantage recommend: error: ") :]
    app = create_app({"DATA_DIR": tmp_path / "data", "RECOMMEND_OPTIONS": {**FAST, "aesthetic_model": model}})
    try:
        client = app.test_client()
        s, auth = new_session(client)
        assert put_video(client, s, auth, clips["lowres"]).status_code == 201
        job_id = client.post(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).get_json()["job_id"]
        job = wait_job(client, s, auth, job_id)
        model = json.loads(
            (app.extensions["vantage"].storage.session_dir(s["id"]) / "cache" / "poses" / "scene.json").read_text()
        )
        assert job["state"] == "failed" and job["error"] == refusal_message(model["poses_quality"]), job
        assert re.sub(r"\d+", "N", job["error"]) == re.sub(r"\d+", "N", cli_message), (job["error"], cli_message)
        assert cli_message.startswith("the camera poses are unreliable: ") and "re-shoot slower" in cli_message
        assert client.get(f"/api/v1/sessions/{s['id']}", headers=auth).get_json()["job"]["error"] == job["error"]
        assert client.get(f"/api/v1/sessions/{s['id']}/recommendation", headers=auth).status_code == 404
        # accepted: past the poses (MPIs being built), then cancelled to keep the test short
        r = client.post(
            f"/api/v1/sessions/{s['id']}/recommendation", headers=auth, json={"accept_unreliable_poses": True}
        )
        past = ("done", "failed", "cancelled", "mpi", "render", "score", "refine", "report")
        job = wait_job(client, s, auth, r.get_json()["job_id"], until=past)
        assert job["state"] in ("running", "done") and job["error"] is None, job
        client.post(f"/api/v1/sessions/{s['id']}/jobs/{job['id']}/cancel", headers=auth)
        wait_job(client, s, auth, job["id"])
    finally:
        app.extensions["vantage"].close()


# ---------------------------------------------------------------- through the real front end (`vantage serve`)


def _send(served, s: dict, headers: dict, body_chunks, length: int | None) -> tuple[int, dict]:
    """PUT a body chunk by chunk (chunked when ``length`` is None; only the head when ``body_chunks`` is None:
    an answer then comes from the head alone); (status, JSON answer)."""
    sock = socket.create_connection(("127.0.0.1", served.port), timeout=60)
    head = [
        f"PUT /api/v1/sessions/{s['id']}/video HTTP/1.1",
        "Host: x",
        f"Authorization: Bearer {s['token']}",
        *(f"{k}: {v}" for k, v in headers.items()),
        f"Content-Length: {length}" if length is not None else "Transfer-Encoding: chunked",
    ]
    sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode())
    try:
        for chunk in body_chunks or ():
            sock.sendall(chunk if length is not None else b"%x\r\n%s\r\n" % (len(chunk), chunk))
        if length is None and body_chunks is not None:
            sock.sendall(b"0\r\n\r\n")
    except (BrokenPipeError, ConnectionResetError):
        pass  # refused early: the answer is waiting
    data = b""
    try:
        while b"\r\n\r\n" not in data or len(data) < data.index(b"\r\n\r\n") + 4 + _length(data):
            more = sock.recv(65536)
            if not more:
                break
            data += more
    except (ConnectionResetError, socket.timeout):
        pass
    sock.close()
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body or b"null")


def _length(data: bytes) -> int:
    for line in data.split(b"\r\n\r\n")[0].split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value)
    return 0


def _pieces(data: bytes, size: int = 1 << 20):
    for i in range(0, len(data), size):
        yield data[i : i + size]


def _peak_rss(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM")


def _reset_peak(pid: int) -> None:
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")  # VmHWM := the current RSS (Linux >= 4.0)
    except OSError as exc:
        pytest.skip(f"cannot reset a process's peak RSS here ({exc})")


def _front_pid(pid: int) -> int:
    """The front end: the child of `vantage serve` running server.app.httpserver."""
    for proc in Path("/proc").iterdir():
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid and b"server.app.httpserver" in (proc / "cmdline").read_bytes():
                return int(proc.name)
        except (OSError, ValueError, IndexError):
            continue
    raise AssertionError("no front end process")


def test_the_front_end_gives_the_video_route_its_own_limit(tmp_path, clips):
    """--max-video-mb 3 with --max-image-mb 1: a 2 MB video body passes the size gate (and is judged: not a video),
    a 2 MB image is a 413; a 4 MB video is a 413 at its head (Content-Length) and once past the limit (chunked), a
    wrong type a 415 at its head; none leaves a file, and the stored video stays."""
    from test_server_hardening import Serve

    served = Serve(tmp_path / "data", "--max-image-mb", "1", "--max-video-mb", "3")
    try:
        s = served.session()
        status, body = _send(served, s, MP4, _pieces(clips["sweep"]), len(clips["sweep"]))
        assert status == 201 and body["video"]["frame_count"] == 30, body
        folder = tmp_path / "data" / "sessions" / s["id"]
        files = sorted(os.listdir(folder))
        junk = b"\x00" * (2 << 20)
        status, body = _send(served, s, MP4, _pieces(junk), len(junk))
        assert status == 400 and body["error"]["code"] == "invalid_video", body
        image = jpeg_bytes(noise_image()) + b"\x00" * (3 << 19)  # 1.5 MB: the image limit holds
        assert served.upload(s, image, {"width": 64, "height": 48})[0] == 413
        status, body = _send(served, s, MP4, None, 4 << 20)  # refused on its head alone
        assert status == 413 and body["error"]["code"] == "too_large", body
        assert "--max-video-mb" in body["error"]["message"]
        big = b"\x00" * (4 << 20)
        status, body = _send(served, s, MP4, _pieces(big, 64 << 10), None)
        assert status == 413 and body["error"]["code"] == "too_large", body
        status, body = _send(served, s, {"Content-Type": "application/octet-stream"}, None, len(big))
        assert status == 415 and "video/mp4" in body["error"]["message"], body
        assert sorted(os.listdir(folder)) == files
        state = served.call("GET", f"/api/v1/sessions/{s['id']}", token=s["token"])[2]
        assert state["video"]["sha256"] == hashlib.sha256(clips["sweep"]).hexdigest()
        assert state["limits"]["max_video_bytes"] == 3 << 20
    finally:
        served.stop()


def test_a_large_upload_is_streamed_not_held_in_memory(tmp_path, clips):
    """64 MiB through the real front end and waitress into Flask: neither process's peak RSS grows by more than
    a quarter of it (reading the body into memory anywhere would add all of it), and the stored file is whole."""
    from test_server_hardening import Serve

    served = Serve(tmp_path / "data", "--max-video-mb", "80")
    try:
        s = served.session()
        assert served.call("GET", f"/api/v1/sessions/{s['id']}", token=s["token"])[0] == 200  # warm
        front = _front_pid(served.proc.pid)
        for pid in (served.proc.pid, front):
            _reset_peak(pid)
        base = {pid: _peak_rss(pid) for pid in (served.proc.pid, front)}
        data = padded_mp4(clips["sweep"], 64 << 20)
        status, body = _send(served, s, MP4, _pieces(data), len(data))
        assert status == 201, body
        assert body["video"]["bytes"] == len(data) and body["video"]["sha256"] == hashlib.sha256(data).hexdigest()
        grown = {pid: _peak_rss(pid) - base[pid] for pid in base}
        assert max(grown.values()) < 16 << 20, {pid: f"{g / 2**20:.1f} MiB" for pid, g in grown.items()}
    finally:
        served.stop()
