"""Files in the data dir: every write goes to a temp file in the same folder and is renamed into place.

Paths are built only from ids the server generated (checked against ``ID_RE``), never from user input.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("vantage.storage")

ID_RE = re.compile(r"^[0-9a-f]{32}$")
FILE_MODE = 0o600  # of every file written here; secure_data_dir(group=...) opens it to the group (0640)


def new_id() -> str:
    """128 random bits, hex."""
    return secrets.token_hex(16)


def is_id(value: str) -> bool:
    return bool(ID_RE.match(value or ""))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Readers see the old file or the new one, never half of it; fsync so a crash keeps the data."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp, _, _ = write_temp(path.parent, [data], prefix=f".{path.name}.")
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def write_temp(folder: Path, chunks, prefix: str = ".upload-") -> tuple[Path, int, str]:
    """Write ``chunks`` (an iterable of bytes) to a new temp file in ``folder`` (fsynced; renamed into place by the
    caller once its content is checked): (path, bytes, sha256). A large upload is never held in memory; whatever
    goes wrong (the iterable raising, e.g. past a size limit, or a full disk) leaves no file behind. A temp file
    that a crash left is removed at the next start (``remove_orphans``: names ending ``.tmp``)."""
    import hashlib

    fd, tmp = tempfile.mkstemp(dir=folder, prefix=prefix, suffix=".tmp")
    digest, size = hashlib.sha256(), 0
    try:
        with os.fdopen(fd, "wb") as f:
            if FILE_MODE != 0o600:
                os.fchmod(f.fileno(), FILE_MODE)
            for chunk in chunks:
                f.write(chunk)
                digest.update(chunk)
                size += len(chunk)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return Path(tmp), size, digest.hexdigest()


@dataclass
class Quota:
    """How much the data folder may hold: at most ``max_bytes`` (None: no fixed cap) and never so much that less
    than ``min_free_fraction`` of its disk stays free (the rest of the machine needs its disk too)."""

    max_bytes: int | None = None
    min_free_fraction: float = 0.10
    rescan_s: float = 30.0  # how often the folder's size is measured again (writes in between are counted)


class Storage:
    """Layout: DATA/sessions/<session>/{views,thumbs}/<view>.<ext>, final-<id>.<ext>, video-<id>.<ext>,
    jobs/<job>/{input,result}."""

    def __init__(self, root: Path, quota: Quota | None = None):
        self.root = Path(root)
        (self.root / "sessions").mkdir(parents=True, exist_ok=True)
        self.quota = quota or Quota()
        self._used: int | None = None
        self._measured = 0.0
        self._used_lock = threading.Lock()

    # ------------------------------------------------------------ quota

    def used_bytes(self) -> int:
        """Bytes under the data folder (measured every ``rescan_s``; counted writes in between)."""
        with self._used_lock:
            if self._used is None or time.monotonic() - self._measured > self.quota.rescan_s:
                self._used = tree_bytes(self.root)
                self._measured = time.monotonic()
            return self._used

    def room_for(self, nbytes: int) -> str | None:
        """None when ``nbytes`` more may be stored; else why not (for a 507)."""
        q = self.quota
        if q.max_bytes is not None and self.used_bytes() + nbytes > q.max_bytes:
            return (
                f"the server's storage quota ({q.max_bytes / 1e9:.3g} GB for all sessions) is reached; "
                "delete old sessions or raise --quota-gb"
            )
        if q.min_free_fraction <= 0:  # the disk check is off: a full disk is then an ENOSPC (still a 507)
            return None
        try:
            disk = shutil.disk_usage(self.root)
        except OSError:
            return None
        if disk.free - nbytes < q.min_free_fraction * disk.total:
            return (
                f"the server's disk is nearly full (it keeps {q.min_free_fraction:.0%} free); free space on it "
                "or delete old sessions"
            )
        return None

    def count(self, nbytes: int) -> None:
        with self._used_lock:
            if self._used is not None:
                self._used = max(0, self._used + nbytes)

    def remove_orphans(self, db) -> int:
        """Remove what interrupted uploads left: temp files, files no row names, folders of deleted sessions."""
        removed = 0
        sessions = self.root / "sessions"
        known = {
            r["id"]: (r["final_json"], r["video_json"])
            for r in db.query("SELECT id, final_json, video_json FROM sessions")
        }
        for folder in list(sessions.iterdir()) if sessions.is_dir() else []:
            if not folder.is_dir():
                continue
            if folder.name not in known:
                if is_id(folder.name):
                    shutil.rmtree(folder, ignore_errors=True)
                    removed += 1
                continue
            named = {r["file"] for r in db.query("SELECT file, thumb FROM views WHERE session_id = ?", (folder.name,))}
            named |= {r["thumb"] for r in db.query("SELECT thumb FROM views WHERE session_id = ?", (folder.name,))}
            import json

            for record in known[folder.name]:  # the final photo, the video
                if record:
                    named.add(json.loads(record).get("file"))
            for sub in ("views", "thumbs", "."):
                for path in (folder / sub).glob("*") if (folder / sub).is_dir() else []:
                    if not path.is_file():
                        continue
                    rel = path.name if sub == "." else f"{sub}/{path.name}"
                    stray = (
                        path.name.endswith(".tmp")
                        or (sub != "." and rel not in named)
                        or (sub == "." and path.name.startswith(("final-", "video-")) and rel not in named)
                    )
                    if stray:
                        path.unlink(missing_ok=True)
                        removed += 1
        if removed:
            log.info("removed %d files and folders left by interrupted uploads or deletes", removed)
        return removed

    def session_dir(self, session_id: str) -> Path:
        if not is_id(session_id):
            raise ValueError("not a server-generated id")
        return self.root / "sessions" / session_id

    def job_dir(self, session_id: str, job_id: str) -> Path:
        if not is_id(job_id):
            raise ValueError("not a server-generated id")
        return self.session_dir(session_id) / "jobs" / job_id

    def file(self, session_id: str, relative: str) -> Path:
        """A file the server named (stored in the database as a path relative to the session folder)."""
        path = (self.session_dir(session_id) / relative).resolve()
        if self.session_dir(session_id).resolve() not in path.parents:
            raise ValueError("path escapes the session folder")
        return path

    def remove_file(self, session_id: str, relative: str) -> None:
        try:
            self.file(session_id, relative).unlink()
        except FileNotFoundError:
            pass

    def remove_tree(self, path: Path) -> None:
        shutil.rmtree(path, ignore_errors=True)


def tree_bytes(root: Path) -> int:
    """Bytes of the regular files under ``root`` (hard links counted once)."""
    total, seen = 0, set()
    for dirpath, _, files in os.walk(root):
        for name in files:
            try:
                st = os.lstat(os.path.join(dirpath, name))
            except OSError:
                continue
            if st.st_nlink > 1:
                if (st.st_dev, st.st_ino) in seen:
                    continue
                seen.add((st.st_dev, st.st_ino))
            total += st.st_blocks * 512 if hasattr(st, "st_blocks") else st.st_size
    return total


def secure_data_dir(root: Path, group: str | None = None) -> int:
    """Private data: umask 077 and the folder 0700 (files 0600); with ``group``, that group may read (umask 027,
    folder 2750 owned by the group, so new files inherit it). Returns the umask set (process-wide: job processes
    inherit it)."""
    root = Path(root)
    if group is None:
        os.umask(0o077)
        os.chmod(root, 0o700)
        mask = 0o077
    else:
        import grp

        try:
            gid = grp.getgrnam(group).gr_gid
        except KeyError:
            raise ValueError(f"no such group: {group}") from None
        global FILE_MODE
        FILE_MODE = 0o640
        os.umask(0o027)
        os.chown(root, -1, gid)
        os.chmod(root, 0o2750)
        mask = 0o027
    for name in ("vantage.sqlite3", "vantage.sqlite3-wal", "vantage.sqlite3-shm"):
        try:
            os.chmod(root / name, 0o666 & ~mask)
        except FileNotFoundError:
            pass
    return mask
