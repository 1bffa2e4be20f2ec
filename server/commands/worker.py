"""`vantage worker`: run recommendation jobs from the queue (`vantage serve --queue`) on this machine.

A Celery worker (threads pool, ``--concurrency`` jobs at once, each in its own pipeline process) on the queue's
Redis; the data folder is the server's, mounted here (docs/server.md, "Scale-out").
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import threading
import time
from pathlib import Path

from server.errors import VantageError

HELP = "run recommendation jobs from the queue of a `vantage serve --queue` (on any machine that reaches it)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--queue",
        required=True,
        metavar="URL",
        help="the queue's Redis, as given to `vantage serve --queue` (redis://[:PASSWORD@]HOST:6379/0)",
    )
    parser.add_argument(
        "--data",
        required=True,
        metavar="DIR",
        help="the server's data folder, as mounted on this machine (a shared filesystem)",
    )
    parser.add_argument("--concurrency", type=int, default=1, help="jobs run at once (default 1)")
    parser.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default=None,
        help="where MPIs are built and rendered (default: cuda when available)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU threads per job (default: the machine's cores divided by --concurrency)",
    )
    parser.add_argument("--name", default=None, help="this worker's name on the dashboard (default HOST-PID)")
    parser.add_argument(
        "--aesthetic-model",
        default=None,
        metavar="ONNX",
        help="plug-in aesthetic model for the jobs (default: the bundled one)",
    )
    parser.add_argument(
        "--nice",
        type=int,
        default=10,
        help="the jobs' CPU priority (default 10: below interactive work on a shared machine; 0 on a "
        "machine that only runs jobs)",
    )
    parser.add_argument(
        "--lease-s",
        type=float,
        default=30.0,
        metavar="SECONDS",
        help="a job's lease: renewed every second while the job runs; a worker silent this long "
        "has its job run again elsewhere (default 30)",
    )
    parser.add_argument(
        "--pipeline",
        default="server.pipeline.recommend:run_recommendation",
        metavar="MODULE:FUNC",
        help=argparse.SUPPRESS,
    )  # a plug-in pipeline (and the tests' failing one)
    from server.commands.recommend import add_resource_arguments

    add_resource_arguments(parser)


def _options(args) -> dict:
    from server.pipeline.budget import MemoryBudget
    from server.pipeline.cache import max_cache_bytes

    options: dict[str, object] = {
        "memory_gb": round(MemoryBudget.from_gb(args.memory_gb, workers=args.concurrency).gb, 3)
    }
    max_cache_bytes(args.cache_max_gb)
    if args.cache_max_gb is not None:
        options["cache_max_gb"] = args.cache_max_gb
    if args.mpi_size is not None:
        if args.mpi_size < 0:
            raise VantageError(f"--mpi-size must be 0 (full resolution) or a number of pixels, got {args.mpi_size}")
        options["mpi_size"] = args.mpi_size
    if args.device is not None:
        options["device"] = args.device
    if args.aesthetic_model:
        model = Path(args.aesthetic_model).expanduser().resolve()
        if not model.is_file():
            raise VantageError(f"--aesthetic-model {model} does not exist")
        options["aesthetic_model"] = str(model)
    return options


def run(args) -> int:
    from server.app.claims import JobClaims
    from server.app.queue_worker import WorkerContext, run_job
    from server.app.taskqueue import QUEUE, TASK, celery_app, check_url, redact, redis_client, unreachable_errors

    url = check_url(args.queue)
    if args.concurrency < 1 or (args.threads is not None and args.threads < 1) or not args.lease_s >= 2:
        raise VantageError("--concurrency and --threads must be at least 1, and --lease-s at least 2")
    if not 0 <= args.nice <= 19:
        raise VantageError(f"--nice must be 0..19, got {args.nice}")
    data = Path(args.data).expanduser().resolve()
    if not (data / "sessions").is_dir():
        raise VantageError(
            f"--data {data} is not a Vantage data folder (no sessions/ in it): mount the server's data folder here"
        )
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise VantageError("--device cuda: no CUDA device is available on this machine")
    options = _options(args)
    from server.pipeline.options import SERVER, job_options

    job_options(options, SERVER)  # the job options every job gets: checked once here, as each job's process does
    client = redis_client(url)
    try:
        client.ping()
    except unreachable_errors() as exc:
        raise VantageError(f"cannot reach the queue at {redact(url)}: {str(exc).splitlines()[0]}") from None
    except Exception as exc:  # a wrong password, a server that is not Redis
        raise VantageError(f"the queue at {redact(url)} refused: {str(exc).splitlines()[0]}") from None
    name = args.name or f"{socket.gethostname()}-{os.getpid()}"
    from server.pipeline.threads import worker_threads

    threads = worker_threads(args.concurrency, args.threads)
    ctx = WorkerContext(
        data=data,
        name=name,
        claims=JobClaims(client),
        function=args.pipeline,
        options=options,
        threads=threads,
        lease_s=args.lease_s,
        nice=args.nice,
    )
    os.umask(0o077)  # as the server's files (vantage serve --group documents a shared group)

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    for noisy in ("celery", "kombu"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    app = celery_app(url)

    @app.task(name=TASK, bind=True, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
    def recommend(self, message):
        outcome = run_job(message, ctx)
        if outcome == "retry":  # an attempt failed for a reason that may pass: Celery sends it again
            raise self.retry(countdown=1, max_retries=None)
        return None

    from celery import signals

    def beat() -> None:
        while not ctx.stopping.wait(5.0):
            try:
                ctx.claims.worker_alive(name)
            except unreachable_errors():
                pass

    @signals.worker_ready.connect(weak=False)
    def _ready(**_):
        try:
            ctx.claims.worker_alive(name)
        except unreachable_errors():
            pass
        if not any(t.name == "vantage-worker-beat" for t in threading.enumerate()):  # (once, even after a restart)
            threading.Thread(target=beat, name="vantage-worker-beat", daemon=True).start()
        print(
            f"Vantage worker {name} ready: queue {redact(url)}, data {data}, {args.concurrency} job(s) at once, "
            f"{threads} thread(s) each, device {args.device or 'auto'}",
            flush=True,
        )

    @signals.worker_shutting_down.connect(weak=False)
    def _stopping(**_):
        ctx.stopping.set()  # running jobs stop and go back to the queue for another worker
        try:
            ctx.claims.worker_gone(name)
        except unreachable_errors():
            pass

    while True:
        worker = app.Worker(
            hostname=f"vantage@{name}",
            pool="threads",
            concurrency=args.concurrency,
            queues=[QUEUE],
            without_gossip=True,
            without_mingle=True,
            without_heartbeat=True,
            quiet=True,
            loglevel="WARNING",
            optimization="fair",
        )
        logging.getLogger("vantage").setLevel(logging.INFO)  # (Celery's logging setup lowers the root level)
        worker.start()
        if ctx.stopping.is_set() or not worker.exitcode:
            break
        # Celery stopped on its own: kombu decodes a message's envelope outside Celery's guard, so bytes in the queue
        # that are not JSON stop the consumer (they run nothing). Whoever wrote them must not take the worker away.
        logging.getLogger("vantage.worker").error(
            "the queue consumer stopped (exit code %s); starting it again", worker.exitcode
        )
        time.sleep(1.0)
    print(f"Vantage worker {name} stopped", flush=True)
    return int(worker.exitcode or 0)
