"""The one way to reach the SQLite database: a connection per thread, WAL journal, schema created on first use."""
from __future__ import annotations

import sqlite3
import threading
from contextlib import contextmanager
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
  id TEXT PRIMARY KEY,
  token_sha256 TEXT NOT NULL,
  created REAL NOT NULL,
  plan_json TEXT,
  coach_state TEXT,
  final_json TEXT,
  result_job TEXT,
  options_json TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS views (
  id TEXT PRIMARY KEY,
  session_id TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
  seq INTEGER NOT NULL,
  idempotency_key TEXT,
  created REAL NOT NULL,
  file TEXT NOT NULL,
  thumb TEXT NOT NULL,
  width INTEGER NOT NULL,
  height INTEGER NOT NULL,
  bytes INTEGER NOT NULL,
  sha256 TEXT NOT NULL,
  meta_json TEXT NOT NULL,
  UNIQUE (session_id, idempotency_key)
);
CREATE INDEX IF NOT EXISTS views_by_session ON views (session_id, seq);
CREATE TABLE IF NOT EXISTS jobs (
  id TEXT PRIMARY KEY,
  session_id TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
  kind TEXT NOT NULL,
  state TEXT NOT NULL,
  stage TEXT NOT NULL DEFAULT '',
  fraction REAL NOT NULL DEFAULT 0,
  error TEXT,
  created REAL NOT NULL,
  started REAL,
  finished REAL,
  cancel_requested INTEGER NOT NULL DEFAULT 0,
  options_json TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS jobs_by_session ON jobs (session_id, created);
CREATE TABLE IF NOT EXISTS ar_sessions (
  session_id TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
  id TEXT NOT NULL,
  created REAL NOT NULL,
  registered REAL,
  method TEXT,
  scene_from_ar_json TEXT,
  photos_json TEXT NOT NULL DEFAULT '[]',
  PRIMARY KEY (session_id, id)
);
"""


class Database:
    """SQLite in WAL mode; each thread gets its own connection (sqlite3 connections are not shareable)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._all: list[sqlite3.Connection] = []
        self._lock = threading.Lock()
        self.connect().executescript(SCHEMA)

    def connect(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA busy_timeout=30000")
            self._local.conn = conn
            with self._lock:
                self._all.append(conn)
        return conn

    @contextmanager
    def transaction(self, immediate: bool = True):
        """BEGIN IMMEDIATE ... COMMIT (rolled back on error): read-check-write sequences are serialised."""
        conn = self.connect()
        conn.execute("BEGIN IMMEDIATE" if immediate else "BEGIN")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def query(self, sql: str, params=()) -> list[sqlite3.Row]:
        return self.connect().execute(sql, params).fetchall()

    def one(self, sql: str, params=()) -> sqlite3.Row | None:
        return self.connect().execute(sql, params).fetchone()

    def execute(self, sql: str, params=()) -> int:
        return self.connect().execute(sql, params).rowcount

    def close(self) -> None:
        with self._lock:
            for conn in self._all:
                try:
                    conn.close()
                except sqlite3.Error:
                    pass
            self._all.clear()
        self._local = threading.local()
