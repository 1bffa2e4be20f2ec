"""Files in the data dir: every write goes to a temp file in the same folder and is renamed into place.

Paths are built only from ids the server generated (checked against ``ID_RE``), never from user input.
"""
from __future__ import annotations

import os
import re
import secrets
import shutil
import tempfile
from pathlib import Path

ID_RE = re.compile(r"^[0-9a-f]{32}$")


def new_id() -> str:
    """128 random bits, hex."""
    return secrets.token_hex(16)


def is_id(value: str) -> bool:
    return bool(ID_RE.match(value or ""))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Readers see the old file or the new one, never half of it; fsync so a crash keeps the data."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


class Storage:
    """Layout: DATA/sessions/<session>/{views,thumbs}/<view>.<ext>, final.<ext>, jobs/<job>/{input,result}."""

    def __init__(self, root: Path):
        self.root = Path(root)
        (self.root / "sessions").mkdir(parents=True, exist_ok=True)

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
