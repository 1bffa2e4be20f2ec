"""A bounded pool of job runners (default 1). Each job runs the pipeline in a child process; progress goes to
the jobs table; a cancel request is passed down the pipe; a job that a restart interrupted is marked failed."""
from __future__ import annotations

import json
import logging
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from server.app.storage import atomic_write_text

log = logging.getLogger("vantage.jobs")
RESTART_REASON = "interrupted by a server restart"
ACTIVE = ("queued", "running")
# share of the whole job each pipeline stage takes (roughly, on a CPU): per-stage fractions -> one overall fraction
STAGE_WEIGHTS = {"starting": 0.02, "poses": 0.13, "mpi": 0.3, "render": 0.2, "score": 0.15, "refine": 0.15,
                 "report": 0.05}


def overall_fraction(stage: str, fraction: float, previous: float) -> float:
    """Overall progress from the pipeline's (stage, fraction-of-stage); never goes backwards."""
    names = list(STAGE_WEIGHTS)
    if stage not in STAGE_WEIGHTS:
        return previous
    done = sum(STAGE_WEIGHTS[n] for n in names[: names.index(stage)])
    total = sum(STAGE_WEIGHTS.values())
    return max(previous, min(0.99, (done + STAGE_WEIGHTS[stage] * fraction) / total))


class JobPool:
    def __init__(self, vantage, workers: int = 1):
        self.v = vantage
        self.workers = max(1, workers)
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._procs: dict[str, subprocess.Popen] = {}
        self._cancel: set[str] = set()
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._mark_interrupted()

    def _mark_interrupted(self) -> None:
        with self.v.db.transaction() as conn:
            conn.execute("UPDATE jobs SET state = 'failed', error = ?, finished = ? WHERE state IN ('queued', 'running')",
                         (RESTART_REASON, time.time()))

    def start(self) -> None:
        if self._threads:
            return
        for i in range(self.workers):
            t = threading.Thread(target=self._loop, name=f"vantage-job-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def submit(self, job_id: str) -> None:
        self.start()
        self._queue.put(job_id)

    def cancel(self, job_id: str) -> None:
        with self._lock:
            self._cancel.add(job_id)
        with self.v.db.transaction() as conn:
            conn.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job_id,))
            conn.execute("UPDATE jobs SET state = 'cancelled', finished = ? WHERE id = ? AND state = 'queued'",
                         (time.time(), job_id))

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

    # ------------------------------------------------------------ running one job

    def _loop(self) -> None:
        while not self._stopping.is_set():
            job_id = self._queue.get()
            if job_id is None:
                return
            try:
                self._run(job_id)
            except Exception as exc:  # never let one job take the runner down
                log.exception("job %s failed", job_id)
                self._finish(job_id, "failed", f"{type(exc).__name__}: {exc}")

    def _update(self, job_id: str, **fields) -> None:
        cols = ", ".join(f"{k} = ?" for k in fields)
        with self.v.db.transaction() as conn:
            conn.execute(f"UPDATE jobs SET {cols} WHERE id = ?", (*fields.values(), job_id))

    def _finish(self, job_id: str, state: str, error: str | None = None) -> None:
        fields = {"state": state, "error": error, "finished": time.time()}
        if state == "done":
            fields["fraction"] = 1.0
            fields["stage"] = "done"
        self._update(job_id, **fields)

    def _run(self, job_id: str) -> None:
        row = self.v.db.one("SELECT * FROM jobs WHERE id = ?", (job_id,))
        if row is None or row["state"] != "queued" or row["cancel_requested"]:
            return
        session_id = row["session_id"]
        self._update(job_id, state="running", started=time.time(), stage="preparing", fraction=0.0)
        job_dir = self.v.storage.job_dir(session_id, job_id)
        try:
            input_path = self._prepare_input(session_id, job_dir)
        except Exception as exc:
            from server.errors import VantageError

            self._finish(job_id, "failed", str(exc) if isinstance(exc, VantageError) else f"{type(exc).__name__}: {exc}")
            return
        out_dir = job_dir / "result"
        out_dir.mkdir(parents=True, exist_ok=True)
        cfg = self.v.config
        spec = {"function": cfg["RECOMMEND_FUNCTION"], "input": str(input_path), "out_dir": str(out_dir),
                "options": {**self._resource_options(session_id), **cfg.get("RECOMMEND_OPTIONS", {}),
                            **json.loads(row["options_json"] or "{}")},
                "nice": cfg.get("JOB_NICE", 19)}
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # the worker imports server.* even from a bare checkout
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        if cfg.get("JOB_THREADS"):
            env["OMP_NUM_THREADS"] = str(cfg["JOB_THREADS"])
        with self._lock:
            if self._stopping.is_set():
                return
            proc = subprocess.Popen([sys.executable, "-m", "server.app.worker"], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True, env=env, cwd=str(job_dir))
            self._procs[job_id] = proc
        messages: queue.Queue = queue.Queue()

        def read() -> None:
            for line in proc.stdout:
                try:
                    messages.put(json.loads(line))
                except json.JSONDecodeError:
                    pass
            messages.put(None)

        threading.Thread(target=read, daemon=True).start()
        proc.stdin.write(json.dumps(spec) + "\n")
        proc.stdin.flush()
        outcome, error, result, cancel_sent, last_write = None, None, None, 0.0, 0.0
        stage, fraction = "starting", 0.0
        try:
            while outcome is None:
                with self._lock:
                    wants_cancel = job_id in self._cancel
                if wants_cancel and not cancel_sent:
                    try:
                        proc.stdin.write("cancel\n")
                        proc.stdin.flush()
                    except OSError:
                        pass
                    cancel_sent = time.monotonic()
                if cancel_sent and time.monotonic() - cancel_sent > cfg.get("CANCEL_GRACE_S", 10):
                    proc.kill()
                    outcome = "cancelled"
                    break
                try:
                    message = messages.get(timeout=0.2)
                except queue.Empty:
                    continue
                if message is None:
                    proc.wait(5)
                    outcome, error = "failed", f"the job's process exited unexpectedly (exit code {proc.returncode})"
                    break
                kind = message[0]
                if kind == "progress":
                    stage = str(message[1])[:80]
                    fraction = overall_fraction(stage, min(1.0, max(0.0, float(message[2]))), fraction)
                    now = time.monotonic()
                    if now - last_write > 0.25:
                        last_write = now
                        self._update(job_id, stage=stage, fraction=fraction)
                elif kind == "done":
                    outcome, result = "done", message[1]
                elif kind == "cancelled":
                    outcome = "cancelled"
                elif kind == "failed":
                    outcome, error = "failed", str(message[1])
        finally:
            try:
                proc.stdin.close()
            except OSError:
                pass
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(1)
            with self._lock:
                self._procs.pop(job_id, None)
                self._cancel.discard(job_id)
        if self._stopping.is_set() and outcome != "done":
            return  # left 'running': the next start marks it failed ("interrupted by a server restart")
        if outcome == "done":
            result_file = out_dir / "result.json"
            if not result_file.exists():
                if result is None:
                    self._finish(job_id, "failed", "the pipeline wrote no result.json")
                    return
                atomic_write_text(result_file, json.dumps(result))
            with self.v.db.transaction() as conn:
                conn.execute("UPDATE sessions SET result_job = ? WHERE id = ?", (job_id, session_id))
            self._finish(job_id, "done")
            self.v.refresh_id(session_id)
        else:
            if outcome == "cancelled":
                self._update(job_id, stage=stage, fraction=fraction)
            self._finish(job_id, outcome or "failed", error)

    def _resource_options(self, session_id: str) -> dict:
        """A job's cache lives in its session's folder (so it goes with the session) and its memory budget is the safe
        share divided among the workers (``vantage serve --memory-gb`` overrides it through RECOMMEND_OPTIONS)."""
        from server.pipeline.budget import default_memory_gb

        return {"cache_dir": str(self.v.storage.session_dir(session_id) / "cache"),
                "memory_gb": round(default_memory_gb(self.workers), 3)}

    def _prepare_input(self, session_id: str, job_dir) -> str:
        """The session's views as a scene folder (all posed: source "ar", metric) or a folder of photos."""
        from server.errors import VantageError

        rows = self.v.db.query("SELECT * FROM views WHERE session_id = ? ORDER BY seq", (session_id,))
        if not rows:
            raise VantageError("the session has no views; capture some first")
        input_dir = job_dir / "input"
        images = input_dir / "images"
        shutil.rmtree(input_dir, ignore_errors=True)
        images.mkdir(parents=True)
        metas = []
        for i, row in enumerate(rows):
            src = self.v.storage.file(session_id, row["file"])
            dst = images / f"view{i:04d}{src.suffix}"
            try:
                os.link(src, dst)
            except OSError:
                shutil.copyfile(src, dst)
            metas.append((dst, row, json.loads(row["meta_json"])))
        if not all("world_from_cam" in m for _, _, m in metas):
            return str(images)  # no AR poses: the pipeline computes them (structure from motion)
        write_ar_scene(input_dir, [(dst, row["width"], row["height"], meta) for dst, row, meta in metas])
        return str(input_dir)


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


def write_ar_scene(folder, items) -> None:
    from server.pipeline.scene import Camera, Scene, View, write_scene

    views = []
    for path, width, height, meta in items:
        K, cam_from_world = view_camera(meta, width, height)
        views.append(View(str(path), Camera(K, int(width), int(height)), cam_from_world,
                          ar_world_from_cam=[float(x) for x in meta["world_from_cam"]]))
    write_scene(Scene(views, units="metric", source="ar", root=folder), folder)

