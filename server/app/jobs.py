"""A bounded pool of job runners (default 1). Each job runs the pipeline in a child process; progress goes to
the jobs table; a cancel request is passed down the pipe; a job that a restart interrupted is marked failed."""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import shutil
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import numpy as np

from server.app.db import is_busy
from server.app.storage import atomic_write_text
from server.pipeline.threads import child_thread_env
from server.app.supervisor import (
    CANCEL,
    GO_ON,
    STAGE_WEIGHTS,  # noqa: F401  (re-exported)
    overall_fraction,  # noqa: F401  (re-exported)
    start_pipeline_process,
    supervise,
)

log = logging.getLogger("vantage.jobs")
RESTART_REASON = "interrupted by a server restart"
ORPHAN_REASON = "the job's process is gone (its runner stopped); start the recommendation again"
ACTIVE = ("queued", "running")


class JobPool:
    """Runner threads taking job ids from one queue, and a supervisor that keeps the pool honest.

    Every state change is a database write retried with backoff (a lock held elsewhere delays a job, never
    strands it); progress writes are best-effort. The supervisor (once a ``watchdog_s``) replaces a runner thread
    that died, retries finishes that could not be written, fails any job marked ``running`` that no runner is
    handling (its process is gone), and requeues a ``queued`` job that no queue holds.
    """

    name = "local"

    def __init__(self, vantage, workers: int = 1, watchdog_s: float = 1.0):
        self.v = vantage
        self.workers = max(1, workers)
        self.watchdog_s = watchdog_s
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._supervisor: threading.Thread | None = None
        self._procs: dict[str, subprocess.Popen] = {}
        self._cancel: set[str] = set()
        self._active: set[str] = set()  # jobs a runner thread is handling now
        self._queued: set[str] = set()  # jobs in self._queue that no runner took yet
        self._unfinished: dict[str, dict] = {}  # final states that could not be written yet (retried)
        self._paths: dict[str, dict[str, str]] = {}  # job -> (view names -> view ids), for errors a client can act on
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._spawned = 0
        self._mark_interrupted()

    def _write(self, fn, what: str, deadline_s: float = 600.0):
        return self.v.db.write(fn, what, deadline_s=deadline_s, stop=self._stopping)

    def _mark_interrupted(self) -> None:
        self._write(
            lambda conn: conn.execute(
                "UPDATE jobs SET state = 'failed', error = ?, finished = ? WHERE state IN ('queued', 'running')",
                (RESTART_REASON, time.time()),
            ),
            "marking interrupted jobs",
        )

    def start(self) -> None:
        with self._lock:
            if self._stopping.is_set():
                return
            self._ensure_runners()
            if self._supervisor is None:
                self._supervisor = threading.Thread(target=self._supervise, name="vantage-job-supervisor", daemon=True)
                self._supervisor.start()

    def _ensure_runners(self) -> None:
        """Replace dead runner threads (called with the lock held)."""
        alive = [t for t in self._threads if t.is_alive()]
        for dead in self._threads:
            if not dead.is_alive():
                log.error("job runner %s died; starting a new one", dead.name)
        while len(alive) < self.workers:
            t = threading.Thread(target=self._loop, name=f"vantage-job-{self._spawned}", daemon=True)
            self._spawned += 1
            t.start()
            alive.append(t)
        self._threads = alive

    def ready(self) -> str | None:
        """None: jobs can be accepted (the local pool always can)."""
        return None

    def submit(self, job_id: str) -> None:
        self.start()
        with self._lock:
            self._queued.add(job_id)
        self._queue.put(job_id)

    def queued(self) -> int:
        """Jobs waiting for a runner (all sessions): the bound on the queue is checked against this."""
        return self.v.db.one("SELECT COUNT(*) AS n FROM jobs WHERE state = 'queued'")["n"]

    def cancel(self, job_id: str) -> None:
        """A queued job is cancelled at once; a running one is told to stop (killed after the grace period).

        A ``running`` job that no runner handles is failed by the supervisor within ``watchdog_s`` (as
        cancelled, since it was asked to stop): an accepted cancel always ends the job.
        """
        with self._lock:
            self._cancel.add(job_id)

        def write(conn):
            conn.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job_id,))
            conn.execute(
                "UPDATE jobs SET state = 'cancelled', finished = ? WHERE id = ? AND state = 'queued'",
                (time.time(), job_id),
            )

        self._write(write, f"cancelling job {job_id}", deadline_s=20.0)

    def shutdown(self, timeout: float = 5.0) -> None:
        self._stopping.set()
        for _ in self._threads:
            self._queue.put(None)
        with self._lock:
            procs = list(self._procs.values())
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()
        if self._supervisor is not None:
            self._supervisor.join(timeout)

    # ------------------------------------------------------------ supervision

    def _supervise(self) -> None:
        while not self._stopping.wait(self.watchdog_s):
            try:
                self.check()
            except Exception:  # the supervisor itself must not die: log and look again next time
                log.exception("job supervisor check failed")

    def check(self) -> None:
        """One supervision pass (see the class docstring); also runs the app's periodic upkeep."""
        with self._lock:
            self._ensure_runners()
            unfinished = dict(self._unfinished)
        for job_id, fields in unfinished.items():
            try:
                self._write_finish(job_id, fields, deadline_s=0)
            except sqlite3.Error:
                continue
            with self._lock:
                self._unfinished.pop(job_id, None)
        rows = self.v.db.query(
            "SELECT id, state, cancel_requested, created FROM jobs WHERE state IN ('queued','running')"
        )
        for row in rows:
            with self._lock:
                handled = row["id"] in self._active or row["id"] in self._unfinished
                waiting = row["id"] in self._queued
            if row["state"] == "running" and not handled:
                if row["cancel_requested"]:
                    state, reason = "cancelled", None
                else:
                    state, reason = "failed", ORPHAN_REASON
                log.error("job %s was running with no runner behind it: marked %s", row["id"], state)
                self._write(
                    lambda conn, r=row, st=state, why=reason: conn.execute(
                        "UPDATE jobs SET state = ?, error = ?, finished = ? WHERE id = ? AND state = 'running'",
                        (st, why, time.time(), r["id"]),
                    ),
                    f"failing orphaned job {row['id']}",
                    deadline_s=0,
                )
            elif row["state"] == "queued" and not handled and not waiting and time.time() - row["created"] > 5:
                log.error("job %s was queued in no queue: queued again", row["id"])
                self.submit(row["id"])
        upkeep = getattr(self.v, "upkeep", None)
        if upkeep is not None:
            upkeep()

    # ------------------------------------------------------------ running one job

    def _loop(self) -> None:
        while not self._stopping.is_set():
            job_id = self._queue.get()
            if job_id is None:
                return
            with self._lock:
                self._queued.discard(job_id)
                self._active.add(job_id)
            try:
                self._run(job_id)
            except Exception as exc:  # never let one job take the runner down
                log.exception("job %s failed", job_id)
                self._finish(job_id, "failed", self._client_message(job_id, f"{type(exc).__name__}: {exc}"))
            finally:
                with self._lock:
                    self._active.discard(job_id)
                    self._cancel.discard(job_id)
                    self._paths.pop(job_id, None)

    def _update(self, job_id: str, **fields) -> None:
        """A progress write: best-effort, a locked database only skips this one."""
        cols = ", ".join(f"{k} = ?" for k in fields)
        try:
            with self.v.db.transaction() as conn:
                conn.execute(f"UPDATE jobs SET {cols} WHERE id = ?", (*fields.values(), job_id))
        except sqlite3.OperationalError as exc:
            if not is_busy(exc):
                raise
            log.warning("job %s: progress not written (%s)", job_id, exc)

    def _write_finish(self, job_id: str, fields: dict, deadline_s: float = 600.0) -> None:
        cols = ", ".join(f"{k} = ?" for k in fields)
        self._write(
            lambda conn: conn.execute(
                f"UPDATE jobs SET {cols} WHERE id = ? AND state IN ('queued','running')", (*fields.values(), job_id)
            ),
            f"finishing job {job_id}",
            deadline_s,
        )

    def _finish(self, job_id: str, state: str, error: str | None = None, **extra) -> None:
        """The job's final state, retried; if even that fails, the supervisor keeps retrying it."""
        fields = {"state": state, "error": error, "finished": time.time(), **extra}
        if state == "done":
            fields["fraction"] = 1.0
            fields["stage"] = "done"
        try:
            self._write_finish(job_id, fields)
        except Exception:
            log.exception("job %s: its final state (%s) could not be written; the supervisor retries it", job_id, state)
            with self._lock:
                self._unfinished[job_id] = fields

    def _client_message(self, job_id: str, message: str) -> str:
        """An error a user can act on: job-folder image names become view ids, server paths disappear."""
        with self._lock:
            names = self._paths.get(job_id, {})
        return client_message(message, names, self.v.config["DATA_DIR"])

    def _start_running(self, job_id: str) -> bool:
        """queued -> running, unless the job was cancelled meanwhile (or another runner took it)."""
        with self._lock:
            if job_id in self._cancel:
                return False
        return self._write(
            lambda conn: (
                conn.execute(
                    "UPDATE jobs SET state = 'running', started = ?, stage = 'preparing', fraction = 0"
                    " WHERE id = ? AND state = 'queued' AND cancel_requested = 0",
                    (time.time(), job_id),
                ).rowcount
                == 1
            ),
            f"starting job {job_id}",
        )

    def _run(self, job_id: str) -> None:
        row = self.v.db.one("SELECT * FROM jobs WHERE id = ?", (job_id,))
        if row is None or row["state"] != "queued" or row["cancel_requested"] or not self._start_running(job_id):
            return
        session_id = row["session_id"]
        job_dir = self.v.storage.job_dir(session_id, job_id)
        try:
            input_path, names = prepare_input(self.v, session_id, job_id, row["input"])
            with self._lock:
                self._paths[job_id] = names
        except Exception as exc:
            from server.errors import VantageError

            message = str(exc) if isinstance(exc, VantageError) else f"{type(exc).__name__}: {exc}"
            self._finish(job_id, "failed", self._client_message(job_id, message))
            return
        out_dir = job_dir / "result"
        out_dir.mkdir(parents=True, exist_ok=True)
        cfg = self.v.config
        spec = {
            "function": cfg["RECOMMEND_FUNCTION"],
            "input": str(input_path),
            "out_dir": str(out_dir),
            "options": {
                **self._resource_options(session_id),
                **cfg.get("RECOMMEND_OPTIONS", {}),
                **json.loads(row["options_json"] or "{}"),
            },
            "nice": cfg.get("JOB_NICE", 19),
        }
        threads = child_thread_env(int(cfg["JOB_THREADS"])) if cfg.get("JOB_THREADS") else {}
        with self._lock:
            if self._stopping.is_set():
                return
            proc = start_pipeline_process(job_dir, threads)
            self._procs[job_id] = proc

        def control():
            with self._lock:
                return CANCEL if job_id in self._cancel else GO_ON

        try:
            end = supervise(
                proc,
                spec,
                control=control,
                grace_s=cfg.get("CANCEL_GRACE_S", 10),
                progress=lambda stage, fraction: self._update(job_id, stage=stage, fraction=fraction),
            )
        finally:
            with self._lock:
                self._procs.pop(job_id, None)
            if row["input"] == "video":
                drop_video_link(job_dir)
        outcome, error, result = end.outcome, end.error, end.result
        if self._stopping.is_set() and outcome != "done":
            return  # left 'running': the next start marks it failed ("interrupted by a server restart")
        if outcome == "done":
            result_file = out_dir / "result.json"
            if not result_file.exists():
                if result is None:
                    self._finish(job_id, "failed", "the pipeline wrote no result.json")
                    return
                atomic_write_text(result_file, json.dumps(result))
            scrub_results(out_dir, job_dir, self.v.config["DATA_DIR"])
            self._write(
                lambda conn: conn.execute("UPDATE sessions SET result_job = ? WHERE id = ?", (job_id, session_id)),
                f"publishing job {job_id}",
            )
            self._finish(job_id, "done")
            self.v.refresh_id(session_id)
        else:
            extra = {"stage": end.stage, "fraction": end.fraction} if outcome == "cancelled" else {}
            self._finish(job_id, outcome or "failed", self._client_message(job_id, error) if error else None, **extra)

    def _resource_options(self, session_id: str) -> dict:
        """A job's cache lives in its session's folder (so it goes with the session) and its memory budget is the safe
        share divided among the workers (``vantage serve --memory-gb`` overrides it through RECOMMEND_OPTIONS)."""
        from server.pipeline.budget import default_memory_gb

        return {
            "cache_dir": str(self.v.storage.session_dir(session_id) / "cache"),
            "memory_gb": round(default_memory_gb(self.workers), 3),
        }


def drop_video_link(job_dir: Path) -> None:
    """A video job's link to the session's video goes when the job ends: it would keep a replaced or deleted
    video's bytes on disk."""
    for link in (Path(job_dir) / "input").glob("video.*"):
        link.unlink(missing_ok=True)


def prepare_input(v, session_id: str, job_id: str, kind: str | None) -> tuple[str, dict[str, str]]:
    """The job's input in its folder, from the session as it is now: (the path the pipeline gets, job-folder image
    names -> view ids for errors a user can act on). Both backends call it; the queue backend at submit, so that a
    worker on another machine needs only the data folder, never the database."""
    job_dir = v.storage.job_dir(session_id, job_id)
    if kind == "video":
        return _prepare_video(v, session_id, job_dir), {}
    return _prepare_views(v, session_id, job_dir)


def _prepare_video(v, session_id: str, job_dir) -> str:
    """The session's video, linked into the job's input folder: the pipeline chooses its frames and poses them
    as `vantage recommend VIDEO` does (SfM cached in the session on the file's name, size and time, so a second
    job on the same video skips it). The link keeps the job's input even if a new upload replaces the video while
    it runs; it is removed when the job ends."""
    from server.errors import VantageError

    row = v.db.one("SELECT video_json FROM sessions WHERE id = ?", (session_id,))
    if row is None or not row["video_json"]:
        raise VantageError("the session's video was deleted before the job started; upload it again")
    src = v.storage.file(session_id, json.loads(row["video_json"])["file"])
    input_dir = job_dir / "input"
    shutil.rmtree(input_dir, ignore_errors=True)
    input_dir.mkdir(parents=True)
    dst = input_dir / f"video{src.suffix}"
    try:
        os.link(src, dst)
    except FileNotFoundError:
        raise VantageError("the session's video was replaced or deleted as the job started; start it again") from None
    except OSError:
        shutil.copy2(src, dst)  # (the same time stamp: the SfM cache still knows it)
    return str(dst)


def _prepare_views(v, session_id: str, job_dir) -> tuple[str, dict[str, str]]:
    """The session's views as a scene folder (all posed: source "ar", metric) or a folder of photos."""
    from server.errors import VantageError

    rows = v.db.query("SELECT * FROM views WHERE session_id = ? ORDER BY seq", (session_id,))
    if not rows:
        raise VantageError("the session has no views; capture some first")
    input_dir = job_dir / "input"
    images = input_dir / "images"
    shutil.rmtree(input_dir, ignore_errors=True)
    images.mkdir(parents=True)
    metas = []
    for i, row in enumerate(rows):
        src = v.storage.file(session_id, row["file"])
        dst = images / f"view{i:04d}{src.suffix}"
        try:
            os.link(src, dst)
        except OSError:
            shutil.copyfile(src, dst)
        metas.append((dst, row, json.loads(row["meta_json"])))
    names = {dst.stem: row["id"] for dst, row, _ in metas}
    if not all("world_from_cam" in m for _, _, m in metas):
        return str(images), names  # no AR poses: the pipeline computes them (structure from motion)
    write_ar_scene(
        input_dir,
        [(dst, row["width"], row["height"], meta) for dst, row, meta in metas],
        scene_subject(stored_marks(v.db, session_id)),
    )
    return str(input_dir), names


def view_camera(meta: dict, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(K for the stored image size, cam_from_world in OpenCV) from what the phone sent."""
    from guidance.frames import K_from_projection, cam_from_world_from_webxr

    mw, mh = meta["width"], meta["height"]
    if "K" in meta:
        K = np.asarray(meta["K"], dtype=np.float64)
    else:
        K = np.asarray(K_from_projection(meta["projection"], mw, mh), dtype=np.float64)
    K = K.copy()
    K[0] *= width / mw
    K[1] *= height / mh
    K[2] = [0.0, 0.0, 1.0]
    return K, np.asarray(cam_from_world_from_webxr(meta["world_from_cam"]), dtype=np.float64)[:3]


def marks_of(subject_json: str | None) -> list[dict]:
    """A session's marks from its ``subject_json`` column (``{"world_from_cam": 16 numbers in the scene frame,
    "created": t}`` each), oldest first."""
    return json.loads(subject_json) if subject_json else []


def stored_marks(db, session_id: str) -> list[dict]:
    """The session's marks, from ``db`` (the service's database: jobs read it outside a request)."""
    row = db.first("SELECT subject_json FROM sessions WHERE id = ?", (session_id,))
    return marks_of(row["subject_json"]) if row else []


def scene_subject(marks: list[dict]) -> dict | None:
    """scene.json's ``subject`` for the marks (OpenCV ``cam_from_world`` 3x4 each), or None without marks."""
    if not marks:
        return None
    from guidance.frames import cam_from_world_from_webxr

    return {"marks": [cam_from_world_from_webxr(m["world_from_cam"])[:3].tolist() for m in marks]}


def write_ar_scene(folder, items, subject: dict | None = None) -> None:
    """scene.json of the session's posed views (source "ar", metric), with the user's marks of the subject."""
    from server.pipeline.scene import Camera, Scene, View, write_scene

    views = []
    for path, width, height, meta in items:
        K, cam_from_world = view_camera(meta, width, height)
        views.append(
            View(
                str(path),
                Camera(K, int(width), int(height)),
                cam_from_world,
                ar_world_from_cam=[float(x) for x in meta["world_from_cam"]],
            )
        )
    extra = {"subject": subject} if subject else {}
    write_scene(Scene(views, units="metric", source="ar", root=folder, extra=extra), folder)


_VIEW_FILE = re.compile(r"""(?:[^\s'"]*/)?images/(view\d{4})\.[A-Za-z]+""")
_ABS_PATH = re.compile(r"""(?<![\w.:])/(?:[^\s'"/:,;()]+/)+([^\s'"/:,;()]*)""")


def client_message(message: str, names: dict[str, str], data_dir) -> str:
    """``message`` with job-folder image names turned into ``view <id>`` and no absolute server path left."""
    out = _VIEW_FILE.sub(lambda m: f"view {names[m.group(1)]}" if m.group(1) in names else "a view", message)
    out = out.replace(str(data_dir), "")
    return _ABS_PATH.sub(lambda m: m.group(1) or "", out)


def scrub_results(out_dir: Path, job_dir: Path, data_dir) -> None:
    """Make result.json and report.html name files relative to the result folder, never by a server path."""
    prefixes = sorted(
        {str(out_dir) + "/", str(job_dir) + "/", str(data_dir) + "/", str(out_dir), str(job_dir), str(data_dir)},
        key=len,
        reverse=True,
    )

    def clean(text: str) -> str:
        for prefix in prefixes:
            text = text.replace(prefix, "")
        return text

    for name in ("result.json", "report.html"):
        path = out_dir / name
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError):
            continue
        cleaned = clean(text)
        if cleaned != text:
            atomic_write_text(path, cleaned)
