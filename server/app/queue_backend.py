"""The `queue` job backend (`vantage serve --queue redis://...`): jobs go to `vantage worker`s through Celery on Redis.

At submit the server writes the job's input into its folder (the workers need the data folder, never the database)
and sends a JSON message. A relay thread mirrors each active job's claim-layer hash from Redis into the jobs table
(state, stage, fraction, worker, attempts, a note) twice a second, and does what only the server does: on ``done``
it renames the committed attempt's folder to ``result/`` and publishes it; a job whose lease expired (its worker
stopped) is queued again for another worker, never failed by a watchdog, until it has had its three attempts.
Redis away: the API answers 503 ``queue_unreachable`` for new jobs, the jobs table keeps what it has, and the relay
picks up where it was when Redis is back (a job Redis lost, e.g. restarted without persistence, is sent again).
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import sqlite3
import threading
import time
from pathlib import Path

from server.app.errors import QueueUnreachable
from server.app.claims import FINAL, MAX_ATTEMPTS, JobClaims
from server.app.jobs import RESTART_REASON, client_message, drop_video_link, prepare_input, scrub_results
from server.app.taskqueue import MESSAGE_FORMAT, QUEUE, TASK, celery_app, redact, redis_client, unreachable_errors

log = logging.getLogger("vantage.jobs")
_ATTEMPT = re.compile(r"attempts/[0-9a-f]{16}")
NO_WORKER_NOTE = "no worker has picked it up yet"
# after Redis comes back, a lease that ran out during the outage is left this long for its worker to renew (it
# beats once a second) before the job is handed to another worker
REACQUIRE_GRACE_S = 15.0


class QueueBackend:
    """The seam's ``queue`` side (see server.app.backends)."""

    name = "queue"

    def __init__(self, vantage, url: str, poll_s: float = 0.5):
        self.v = vantage
        self.url = url
        self.poll_s = poll_s
        self.redis = redis_client(url)
        self.claims = JobClaims(self.redis)
        self.celery = celery_app(url)
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._sync_lock = threading.Lock()  # one relay pass at a time (the relay thread, a cancel's request thread)
        self._reachable: bool | None = None
        self._back_since = float("-inf")  # when Redis was last reachable again after an outage
        self._submitting: set[str] = set()  # jobs whose row exists but whose submit has not told Redis yet
        self._mark_interrupted()

    def _write(self, fn, what: str, deadline_s: float = 30.0):
        return self.v.db.write(fn, what, deadline_s=deadline_s, stop=self._stopping)

    def _mark_interrupted(self) -> None:
        """Jobs the local pool was running when the server stopped are gone; queued ones live on in Redis."""
        self._write(
            lambda conn: conn.execute(
                "UPDATE jobs SET state = 'failed', error = ?, finished = ? WHERE state IN ('queued', 'running')"
                " AND COALESCE(backend, 'local') = 'local'",
                (RESTART_REASON, time.time()),
            ),
            "marking interrupted jobs",
        )

    # ------------------------------------------------------------ the seam

    def start(self) -> None:
        with self._lock:
            if self._thread is None and not self._stopping.is_set():
                self._thread = threading.Thread(target=self._loop, name="vantage-queue-relay", daemon=True)
                self._thread.start()

    def ready(self) -> str | None:
        try:
            self.redis.ping()
        except unreachable_errors() as exc:
            return f"cannot reach Redis at {redact(self.url)}: {_reason(exc)}"
        except Exception as exc:  # e.g. a wrong password: still the queue's problem, never a 500
            return f"Redis at {redact(self.url)} refused: {_reason(exc)}"
        return None

    def submit(self, job_id: str) -> None:
        """Write the job's input and send its message; QueueUnreachable (the job row and folder removed) if Redis
        is away."""
        with self._lock:
            self._submitting.add(job_id)
        try:
            self._submit(job_id)
        finally:
            with self._lock:
                self._submitting.discard(job_id)

    def _submit(self, job_id: str) -> None:
        row = self.v.db.one("SELECT * FROM jobs WHERE id = ?", (job_id,))
        if row is None:
            return
        try:
            input_path, names = prepare_input(self.v, row["session_id"], job_id, row["input"])
        except Exception as exc:
            from server.errors import VantageError

            error = str(exc) if isinstance(exc, VantageError) else f"{type(exc).__name__}: {exc}"
            self._finish(job_id, "failed", client_message(error, {}, self.v.config["DATA_DIR"]))
            return
        message = self._message(row, input_path)
        try:
            self.claims.queued(job_id, message, names)
            self._send(message)
        except Exception as exc:
            self._discard(row)
            raise QueueUnreachable(f"cannot reach Redis at {redact(self.url)}: {_reason(exc)}") from None
        self._set(job_id, note=NO_WORKER_NOTE)
        self.start()

    def cancel(self, job_id: str) -> None:
        """Recorded at once; passed to Redis now, or by the relay once Redis is reachable again."""
        self._write(
            lambda conn: conn.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job_id,)),
            f"cancelling job {job_id}",
            deadline_s=20.0,
        )
        try:
            self.claims.cancel(job_id)
            self.sync([job_id])
        except unreachable_errors():
            pass

    def queued(self) -> int:
        return self.v.db.one("SELECT COUNT(*) AS n FROM jobs WHERE state = 'queued'")["n"]

    def check(self) -> None:
        self.sync()
        upkeep = getattr(self.v, "upkeep", None)
        if upkeep is not None:
            upkeep()

    def shutdown(self, timeout: float = 5.0) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout)
        try:
            self.redis.close()
        except Exception:
            pass

    # ------------------------------------------------------------ sending

    def _message(self, row, input_path: str) -> dict:
        job_dir = self.v.storage.job_dir(row["session_id"], row["id"])
        from server.pipeline.options import QUEUE, job_option_names

        # the server's own options that travel (plain values: a message never names a path or a model; the worker
        # brings its own), then the client's; the worker checks them with the same options.job_options
        travels = set(job_option_names(QUEUE))
        options = {
            **{k: v for k, v in self.v.config.get("RECOMMEND_OPTIONS", {}).items() if k in travels},
            **json.loads(row["options_json"] or "{}"),
        }
        return {
            "format": MESSAGE_FORMAT,
            "job": row["id"],
            "session": row["session_id"],
            "input": Path(input_path).relative_to(job_dir).as_posix(),
            "options": options,
        }

    def _send(self, message: dict) -> None:
        self.celery.send_task(TASK, args=[message], queue=QUEUE, retry=False, serializer="json")

    def _discard(self, row) -> None:
        self._write(
            lambda conn: conn.execute("DELETE FROM jobs WHERE id = ?", (row["id"],)), f"removing unsent job {row['id']}"
        )
        shutil.rmtree(self.v.storage.job_dir(row["session_id"], row["id"]), ignore_errors=True)

    def _resend(self, row) -> None:
        """Redis does not know an active job (it lost its data): the job's input is still in its folder."""
        job_dir = self.v.storage.job_dir(row["session_id"], row["id"])
        input_dir = job_dir / "input"
        if row["input"] == "video":
            found = sorted(input_dir.glob("video.*"))
            path = found[0] if found else None
        else:
            path = input_dir if (input_dir / "scene.json").exists() else input_dir / "images"
        if path is None or not path.exists():
            self._finish(row["id"], "failed", "the job's input is gone from the data folder; start it again")
            return
        message = self._message(row, str(path))
        self.claims.queued(row["id"], message)
        self._send(message)
        log.warning("job %s: Redis did not know it (restarted without its data?): sent again", row["id"])

    # ------------------------------------------------------------ the relay

    def _loop(self) -> None:
        while not self._stopping.wait(self.poll_s):
            try:
                self.check()
            except Exception:  # the relay must not die: log and look again next time
                log.exception("queue relay pass failed")

    def sync(self, only: list[str] | None = None) -> None:
        """One relay pass over the active queue jobs (or ``only`` those)."""
        with self._sync_lock:
            self._sync(only)

    def _sync(self, only: list[str] | None) -> None:
        rows = self.v.db.query("SELECT * FROM jobs WHERE state IN ('queued', 'running') AND backend = 'queue'")
        if only is not None:
            rows = [r for r in rows if r["id"] in only]
        if not rows:
            return
        try:
            snap = self.claims.snapshot([r["id"] for r in rows])
            workers = self.claims.live_workers()
        except unreachable_errors() as exc:
            if self._reachable is not False:
                log.warning(
                    "the queue (Redis at %s) is unreachable: %s; jobs go on when it is back",
                    redact(self.url),
                    _reason(exc),
                )
            self._reachable = False
            for row in rows:
                self._set(row["id"], note="the queue is unreachable; the job goes on when it is back", row=row)
            return
        if self._reachable is False:
            log.info("the queue (Redis at %s) is reachable again", redact(self.url))
            self._back_since = time.monotonic()
        self._reachable = True
        for row in rows:
            try:
                self._sync_one(row, snap[row["id"]], workers)
            except unreachable_errors():
                return
            except sqlite3.OperationalError as exc:
                log.warning("job %s: not mirrored this time (%s)", row["id"], exc)

    def _sync_one(self, row, st, workers: list[str]) -> None:
        job_id = row["id"]
        if st is None:
            with self._lock:
                submitting = job_id in self._submitting
            if not submitting and time.time() - row["created"] > 10:  # (not a job being submitted right now)
                self._resend(row)
            return
        if row["cancel_requested"] and not st.cancel:
            self.claims.cancel(job_id)
            st = self.claims.snapshot([job_id])[job_id]
        if st.state == "running" and not st.leased and time.monotonic() - self._back_since > REACQUIRE_GRACE_S:
            outcome = self.claims.expire(job_id, MAX_ATTEMPTS)
            if outcome == "requeued" and st.message:
                self._send(st.message)  # (Celery may also deliver the old copy again: the claim keeps it to one)
                log.warning("job %s: its worker %s stopped; queued again for another worker", job_id, st.worker)
            st = self.claims.snapshot([job_id])[job_id]
        if st.state in FINAL:
            self._finalize(row, st)
        elif st.state == "running":
            self._set(
                job_id,
                row=row,
                state="running",
                started=row["started"] or st.started or time.time(),
                stage=(st.stage or "starting")[:80],
                fraction=max(row["fraction"], st.fraction),
                worker=st.worker[:80] if st.worker else None,
                attempts=st.attempts,
                note=None,
            )
        else:
            if st.attempts:
                note = (
                    f"waiting for another worker to take it over ({st.last_error or 'its attempt failed'}; "
                    f"attempt {st.attempts + 1} of {MAX_ATTEMPTS} next)"
                )
            else:
                note = NO_WORKER_NOTE + ("" if workers else " (no worker is connected to the queue)")
            self._set(job_id, row=row, state="queued", attempts=st.attempts, note=note)

    def _set(self, job_id: str, row=None, **fields) -> None:
        """Write what changed (progress writes are best-effort: a locked database skips one pass)."""
        if row is not None:
            fields = {k: v for k, v in fields.items() if row[k] != v}
        if not fields:
            return
        cols = ", ".join(f"{k} = ?" for k in fields)
        try:
            with self.v.db.transaction() as conn:
                conn.execute(
                    f"UPDATE jobs SET {cols} WHERE id = ? AND state IN ('queued', 'running')",
                    (*fields.values(), job_id),
                )
        except sqlite3.OperationalError as exc:
            log.warning("job %s: progress not written (%s)", job_id, exc)

    def _finish(self, job_id: str, state: str, error: str | None = None, **extra) -> None:
        fields = {"state": state, "error": error, "finished": time.time(), "note": None, **extra}
        if state == "done":
            fields.update(fraction=1.0, stage="done")
        cols = ", ".join(f"{k} = ?" for k in fields)
        self._write(
            lambda conn: conn.execute(
                f"UPDATE jobs SET {cols} WHERE id = ? AND state IN ('queued','running')", (*fields.values(), job_id)
            ),
            f"finishing job {job_id}",
        )

    def _finalize(self, row, st) -> None:
        """The job's end, from Redis into the jobs table; on ``done`` its committed attempt becomes ``result/``."""
        job_id, session_id = row["id"], row["session_id"]
        job_dir = self.v.storage.job_dir(session_id, job_id)
        if row["input"] == "video":
            drop_video_link(job_dir)
        who = {"worker": st.worker[:80] if st.worker else None, "attempts": st.attempts}
        published = st.state == "done" and self._publish(job_dir, st.result)
        if published:
            scrub_results(job_dir / "result", job_dir, self.v.config["DATA_DIR"])
        # Before the state changes: whoever sees the job ended sees its folder as it stays.
        shutil.rmtree(job_dir / "attempts", ignore_errors=True)
        if published:
            self._write(
                lambda conn: conn.execute("UPDATE sessions SET result_job = ? WHERE id = ?", (job_id, session_id)),
                f"publishing job {job_id}",
            )
            self._finish(job_id, "done", **who)
            self.v.refresh_id(session_id)
        elif st.state == "done":
            self._finish(
                job_id,
                "failed",
                "the worker's result is not in the server's data folder (do the "
                "server and the workers share one data folder?)",
                **who,
            )
        else:
            error = client_message(st.error[:2000], st.names or {}, self.v.config["DATA_DIR"]) if st.error else None
            extra = (
                {"stage": st.stage or row["stage"], "fraction": max(row["fraction"], st.fraction)}
                if st.state == "cancelled"
                else {}
            )
            self._finish(job_id, st.state, error, **who, **extra)
        self.claims.forget(job_id)

    @staticmethod
    def _publish(job_dir: Path, result: str | None) -> bool:
        """Rename the committed attempt's folder to ``result/`` (once: a second pass finds it done)."""
        dst = job_dir / "result"
        if result and _ATTEMPT.fullmatch(result):
            src = job_dir / result
            if (src / "result.json").is_file():
                if dst.exists():
                    shutil.rmtree(dst)
                src.rename(dst)
        return (dst / "result.json").is_file()


def _reason(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text.splitlines()[0][:200]
