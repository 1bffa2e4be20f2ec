"""The thread-count policy, in one place: how many CPU threads a heavy step may use, and how a parent (the job pool,
a queue worker, a benchmark) hands a child process its share.

A child gets ``VANTAGE_THREADS`` (read here, for torch's steps) and ``OMP_NUM_THREADS`` (read by the OpenMP runtimes
of torch, OpenCV and onnxruntime when they start) set alike."""

from __future__ import annotations

import os

THREADS_ENV = "VANTAGE_THREADS"


def configured_threads() -> int | None:
    """``VANTAGE_THREADS`` when it is a positive whole number, else None."""
    env = os.environ.get(THREADS_ENV)
    if env and env.isdigit() and int(env) > 0:
        return int(env)
    return None


def step_threads() -> int:
    """Threads for a heavy CPU step: ``VANTAGE_THREADS`` if set, else all cores, but one thread when the machine is
    already oversubscribed (OpenMP workers spinning against other processes cost 2-4x, measured)."""
    n = os.cpu_count() or 1
    configured = configured_threads()
    if configured is not None:
        return configured
    if hasattr(os, "getloadavg") and os.getloadavg()[0] > n:
        return 1
    return n


def sfm_threads() -> int:
    """pycolmap's thread count for SIFT and matching: all cores, at most 8 (more gained nothing)."""
    return max(1, min(os.cpu_count() or 1, 8))


def analysis_workers(threads: int | None = None) -> int:
    """Worker processes for the attribute estimators: ``threads`` when given, else the cores, at most 4."""
    return threads or min(4, os.cpu_count() or 1)


def worker_threads(concurrency: int, threads: int | None = None) -> int:
    """CPU threads of each job a ``vantage worker`` runs ``concurrency`` of at once: ``threads`` when given, else an
    equal share of the cores."""
    return threads or max(1, (os.cpu_count() or 1) // concurrency)


def child_thread_env(threads: int) -> dict[str, str]:
    """The environment entries that give a child process ``threads`` CPU threads."""
    return {"OMP_NUM_THREADS": str(threads), THREADS_ENV: str(threads)}
