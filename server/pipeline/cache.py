"""The user cache (``$VANTAGE_CACHE_DIR`` or ``~/.cache/vantage``) with a size cap and least-recently-used eviction.

An *entry* is one unit the pipeline reuses as a whole: an MPI set (a folder ``mpi-<key>``), the poses computed from a
folder of photos (``poses``) or the bounds triangulated for a scene (``triangulated``). Its last use is the folder's
modification time (the pipeline touches it on every reuse). The cap (``--cache-max-gb``, ``$VANTAGE_CACHE_MAX_GB``,
default ``DEFAULT_MAX_GB``) applies between jobs: before a job builds, older entries are evicted to make room for what
it will write; after it, to bring the cache under the cap again. A running job *leases* its own folder, so no other
job (another server worker, another command) evicts what it is using; a lease of a process that died is ignored.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from server.errors import VantageError

DEFAULT_MAX_GB = 2.0
ENTRY_NAMES = ("poses", "triangulated")  # besides mpi-* folders
MAX_DEPTH = 4  # entries lie at most this deep below the root
LEASES = ".leases"
GB = 1024**3


def cache_root() -> Path:
    return Path(os.environ.get("VANTAGE_CACHE_DIR") or Path.home() / ".cache" / "vantage")


def max_cache_bytes(max_gb: float | None = None) -> int:
    """The cap in bytes: ``max_gb`` if given, else ``$VANTAGE_CACHE_MAX_GB``, else ``DEFAULT_MAX_GB``."""
    source = "--cache-max-gb"
    if max_gb is None:
        env = os.environ.get("VANTAGE_CACHE_MAX_GB")
        if env:
            source = "VANTAGE_CACHE_MAX_GB"
            try:
                max_gb = float(env)
            except ValueError:
                raise VantageError(f"VANTAGE_CACHE_MAX_GB must be a number of GB, got {env!r}") from None
        else:
            max_gb = DEFAULT_MAX_GB
    if not max_gb >= 0:  # (also NaN)
        raise VantageError(f"{source} must be a number of GB, 0 or more, got {max_gb}")
    return int(float(max_gb) * GB)


@dataclass(frozen=True)
class Entry:
    path: Path
    bytes: int
    last_used: float


def folder_bytes(path: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(path):
        for name in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(dirpath, name)).st_size
    return total


def cache_bytes(root: Path) -> int:
    """Bytes the cache holds (its bookkeeping of leases aside)."""
    root = Path(root)
    if not root.is_dir():
        return 0
    return sum(
        folder_bytes(p) if p.is_dir() else p.stat().st_size
        for p in root.iterdir()
        if p.name != LEASES and not p.is_symlink()
    )


def _is_entry(path: Path) -> bool:
    return path.name.startswith("mpi-") or path.name in ENTRY_NAMES


def entries(root: Path) -> list[Entry]:
    """The cache's entries, least recently used first."""
    found: list[Entry] = []

    def walk(folder: Path, depth: int) -> None:
        try:
            children = [p for p in folder.iterdir() if p.is_dir() and not p.is_symlink() and not p.name.startswith(".")]
        except OSError:
            return
        for child in children:
            if _is_entry(child):
                with contextlib.suppress(OSError):
                    found.append(Entry(child, folder_bytes(child), child.stat().st_mtime))
            elif depth < MAX_DEPTH:
                walk(child, depth + 1)

    if Path(root).is_dir():
        walk(Path(root), 1)
    return sorted(found, key=lambda e: e.last_used)


def touch(path: Path) -> None:
    """Mark an entry as just used."""
    with contextlib.suppress(OSError):
        os.utime(path)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def leased_paths(root: Path) -> list[Path]:
    """Folders leased by running processes (stale leases are removed)."""
    out: list[Path] = []
    folder = Path(root) / LEASES
    for lease in folder.glob("*.json") if folder.is_dir() else []:
        try:
            doc = json.loads(lease.read_text())
            pid = int(doc["pid"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if not _alive(pid):
            lease.unlink(missing_ok=True)
            continue
        out.extend(Path(p) for p in doc.get("paths", []))
    return out


@contextlib.contextmanager
def lease(root: Path, paths: list[Path]):
    """While the block runs, no eviction (by any process) touches ``paths`` or what lies below them."""
    folder = Path(root) / LEASES
    folder.mkdir(parents=True, exist_ok=True)
    file = folder / f"{os.getpid()}-{uuid.uuid4().hex[:8]}.json"
    file.write_text(
        json.dumps({"pid": os.getpid(), "started": time.time(), "paths": [str(Path(p).resolve()) for p in paths]})
    )
    try:
        yield
    finally:
        file.unlink(missing_ok=True)


def _protected(path: Path, leased: list[Path]) -> bool:
    p = path.resolve()
    return any(p == q or q in p.parents or p in q.parents for q in leased)


@dataclass
class Eviction:
    freed_bytes: int
    removed: list[Path]
    total_bytes: int  # of the cache after eviction
    cap_bytes: int

    @property
    def over_cap(self) -> bool:
        return self.total_bytes > self.cap_bytes


def enforce_cap(root: Path, cap_bytes: int, extra_bytes: int = 0) -> Eviction:
    """Evict least-recently-used, unleased entries until the cache plus ``extra_bytes`` (what a job is about to
    write) fits under ``cap_bytes``. Leased entries are never evicted, so the cache may stay over the cap."""
    root = Path(root)
    if not root.is_dir():
        return Eviction(0, [], 0, cap_bytes)
    total = cache_bytes(root)
    leased = leased_paths(root)
    freed, removed = 0, []
    for entry in entries(root):
        if total + extra_bytes <= cap_bytes:
            break
        if _protected(entry.path, leased):
            continue
        shutil.rmtree(entry.path, ignore_errors=True)
        freed += entry.bytes
        total -= entry.bytes
        removed.append(entry.path)
    return Eviction(freed, removed, total, cap_bytes)


def clear(root: Path) -> Eviction:
    """Remove every unleased entry (and any empty folders left behind)."""
    result = enforce_cap(root, -1)
    root = Path(root)
    for dirpath, _dirnames, _filenames in sorted(os.walk(root), key=lambda t: -len(t[0])) if root.is_dir() else []:
        path = Path(dirpath)
        if path != root and LEASES not in path.parts and not any(path.iterdir()):
            with contextlib.suppress(OSError):
                path.rmdir()
    result.total_bytes = cache_bytes(root)
    return result
