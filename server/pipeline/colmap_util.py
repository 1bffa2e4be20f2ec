"""Small pycolmap helpers used by structure from motion and known-pose triangulation: COLMAP's log capture, the
feature database opened with ``with`` (closed in ``finally``), and the option sets every step shares."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from pathlib import Path
from typing import Iterator

LOG_NAME = "colmap.log"
DB_NAME = "database.db"

_FD_LOCK = threading.Lock()  # the log capture redirects the process's fd 1/2: one capture at a time


@contextlib.contextmanager
def colmap_log(path: Path) -> Iterator[Path]:
    """Send everything written to fd 1 and 2 (COLMAP's glog, Ceres) to ``path`` for the duration."""
    import pycolmap

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.logging.minloglevel = 0
    with _FD_LOCK:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        saved = {n: os.dup(n) for n in (1, 2)}
        try:
            for n in (1, 2):
                os.dup2(fd, n)
            yield path
        finally:
            for n, s in saved.items():
                os.dup2(s, n)
                os.close(s)
            os.close(fd)


@contextlib.contextmanager
def database(path: Path):
    """The COLMAP database at ``path`` (created when missing), closed when the block ends, whatever happens."""
    import pycolmap

    db = pycolmap.Database.open(str(path))
    try:
        yield db
    finally:
        db.close()


def threads() -> int:
    """Threads for pycolmap's CPU work (``threads.sfm_threads``: the machine's cores, at most 8)."""
    from server.pipeline.threads import sfm_threads

    return sfm_threads()


def extraction_options(max_size: int, max_features: int | None = None, upsample: bool = False):
    """SIFT on the image downscaled to ``max_size`` (keypoints come back in full-resolution pixels). No upsampled
    first octave (``upsample``: only for refining known poses from small photos): on flower's SfM it costs 3-4x the
    time for no gain in accuracy. ``max_features`` caps the features per image (COLMAP's default 8192 when None)."""
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_size)
    extraction.num_threads = threads()
    extraction.use_gpu = False
    extraction.sift.first_octave = -1 if upsample else 0
    if max_features is not None:
        extraction.sift.max_num_features = int(max_features)
    return extraction


def matching_options():
    """Feature matching on the CPU with `threads` threads."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads()
    matching.use_gpu = False
    return matching


def verification_options(seed: int):
    """Two-view geometric verification with a seeded RANSAC."""
    import pycolmap

    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    return verification
