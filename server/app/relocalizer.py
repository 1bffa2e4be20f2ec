"""The localizer's own small worker process: relocalization answers beside a running recommendation job.

The recommendation runs in its own lowest-priority process; localizing a photo (SIFT, matching, RANSAC) is a second
CPU-bound task that must neither wait for that job nor hold the request threads' GIL or their CPU, so it runs in one
long-lived process of its own, niced between the two and on one OpenCV thread, which keeps each session's map (features
of the basis views, triangulated points) between requests (server/pipeline/locate.py: ``localize_request``).
"""

from __future__ import annotations

import multiprocessing
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout

from server.app.errors import ApiError

TIMEOUT_S = 60.0
NICE = 8  # below the request threads (guidance stays fast), above the recommendation job (nice 19)


class Relocalizer:
    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=_lower_priority
                )
            return self._pool

    def warm(self, spec: dict) -> None:
        """Build the session's map in the background (a new AR session is about to send photos)."""
        try:
            self._executor().submit(_call, {**spec, "photo": None})
        except RuntimeError:  # shutting down
            pass

    def localize(self, spec: dict, timeout: float = TIMEOUT_S) -> dict:
        try:
            future = self._executor().submit(_call, spec)
            return future.result(timeout=timeout)
        except FutureTimeout:
            raise ApiError(503, "localizing the photo took too long; try again", code="relocalization_busy") from None
        except Exception as exc:  # the worker died (memory) or the pool is shutting down: a fresh one next time
            with self._lock:
                if self._pool is not None:
                    self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
            if isinstance(exc, ApiError):
                raise
            raise ApiError(
                503, f"the photo could not be localized ({type(exc).__name__}); try again", code="relocalization_failed"
            ) from None

    def shutdown(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None


def _lower_priority() -> None:
    import os

    import cv2

    try:
        os.nice(NICE)
    except OSError:
        pass
    cv2.setNumThreads(1)  # one core for the localizer: the other stays free for the server's request threads


def _call(spec: dict) -> dict:
    from server.pipeline.locate import LocateError, localize_request

    try:
        return localize_request(spec)
    except LocateError as exc:
        return {"success": False, "inliers": 0, "matches": 0, "cam_from_world": None, "message": str(exc)}
