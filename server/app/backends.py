"""The job-backend seam: where a recommendation job runs.

``local`` (server.app.jobs.JobPool, the default): runner threads in the server, each job in a child process on this
machine; nothing else to install. ``queue`` (server.app.queue_backend.QueueBackend, `vantage serve --queue
redis://...`): each job goes to a Celery queue on Redis and runs on whichever `vantage worker` takes it.

Both answer the same calls, so the API, the jobs table and the dashboard do not care which one runs:
``name``, ``start()``, ``ready() -> None | why not``, ``submit(job_id)`` (the row is inserted, queued),
``cancel(job_id)``, ``queued() -> int``, ``check()`` (one supervision pass), ``shutdown()``; ``submit`` raises
``server.app.errors.QueueUnreachable`` when the queue cannot take the job now.
"""

from __future__ import annotations


def make_backend(vantage, config: dict):
    if config.get("QUEUE_URL"):
        from server.app.queue_backend import QueueBackend

        return QueueBackend(vantage, config["QUEUE_URL"], poll_s=float(config.get("QUEUE_POLL_S", 0.5)))
    from server.app.jobs import JobPool

    return JobPool(vantage, workers=int(config["JOB_WORKERS"]), watchdog_s=float(config["WATCHDOG_S"]))
