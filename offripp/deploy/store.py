"""The planning service's mission log in SQLite: every mission's request and every
measurements request, in order, so a restarted service rebuilds each open mission by
replaying them (the planners are deterministic given their seed, LSTM state included).

Schema::

    missions(id TEXT PRIMARY KEY, token_sha256 TEXT, request TEXT (JSON), status TEXT
             ('open' | 'done' | 'deleted' | 'expired'), created REAL, updated REAL)
    events(mission_id TEXT, seq INTEGER, request TEXT (JSON), decision TEXT (JSON),
           PRIMARY KEY (mission_id, seq))

(``updated``, the time of the mission's last request, was added later: a log written
before it gets the column on opening, its rows read ``created`` instead.)

A measurements request is written in the same transaction as the mission's new status,
after the decision was computed and before it is answered; the write-ahead log
(``journal_mode=WAL``) makes a committed row survive a SIGKILL of the service, and
``synchronous=FULL`` (the default here) a power loss as well: a commit returns only once
the log is on disk (``synchronous="NORMAL"`` is faster but may lose the last commits
when the power fails, and a robot would then be ahead of the log without knowing).

One process at a time: the store holds an exclusive lock on ``state_dir/missions.lock``
while it is open; a second store on the same folder (another ``offripp serve``, another
uvicorn worker) raises :class:`StateDirInUse` instead of interleaving writes.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any, Iterator

try:  # POSIX; elsewhere the lock file is advisory only
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

SYNCHRONOUS_MODES = ("FULL", "NORMAL", "EXTRA")


class StateDirInUse(RuntimeError):
    """Another process has the state directory open."""


def token_digest(token: str) -> str:
    """The stored form of a bearer token (the token itself is never stored)."""
    return hashlib.sha256(token.encode()).hexdigest()


class MissionStore:
    """Thread-safe access to ``state_dir/missions.sqlite``, by one process at a time.

    Args:
        state_dir: the folder of the log (created).
        synchronous: SQLite's ``synchronous`` setting, ``"FULL"`` (default: a commit
            survives a power loss) or ``"NORMAL"`` (survives a crash of the process only).
    """

    def __init__(self, state_dir: str | Path, synchronous: str = "FULL") -> None:
        if synchronous.upper() not in SYNCHRONOUS_MODES:
            raise ValueError(f"synchronous must be one of {SYNCHRONOUS_MODES}, got {synchronous!r}")
        self.path = Path(state_dir) / "missions.sqlite"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock_file = _lock_state_dir(self.path.parent / "missions.lock")
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute(f"PRAGMA synchronous={synchronous.upper()}")
        self._db.executescript("""
            CREATE TABLE IF NOT EXISTS missions (id TEXT PRIMARY KEY, token_sha256 TEXT NOT NULL,
                request TEXT NOT NULL, status TEXT NOT NULL, created REAL NOT NULL, updated REAL);
            CREATE TABLE IF NOT EXISTS events (mission_id TEXT NOT NULL, seq INTEGER NOT NULL,
                request TEXT NOT NULL, decision TEXT NOT NULL, PRIMARY KEY (mission_id, seq));
        """)
        columns = {row[1] for row in self._db.execute("PRAGMA table_info(missions)")}
        if "updated" not in columns:  # a log written before the column existed
            self._db.execute("ALTER TABLE missions ADD COLUMN updated REAL")

    def create(self, mission_id: str, token: str, request: dict[str, Any], status: str) -> None:
        now = time.time()
        with self._lock:
            self._db.execute("INSERT INTO missions (id, token_sha256, request, status, created, updated) "
                             "VALUES (?, ?, ?, ?, ?, ?)",
                             (mission_id, token_digest(token), json.dumps(request), status, now, now))

    def append(self, mission_id: str, seq: int, request: dict[str, Any], decision: dict[str, Any],
               status: str) -> None:
        """Log measurements request ``seq`` and its decision; the mission's status becomes
        ``status`` unless it was deleted meanwhile (a delete is final)."""
        with self._lock:
            self._db.execute("BEGIN")
            try:
                self._db.execute("INSERT INTO events VALUES (?, ?, ?, ?)",
                                 (mission_id, seq, json.dumps(request), json.dumps(decision)))
                self._db.execute("UPDATE missions SET status = CASE WHEN status = 'deleted' THEN status ELSE ? END, "
                                 "updated = ? WHERE id = ?", (status, time.time(), mission_id))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def set_status(self, mission_id: str, status: str) -> None:
        with self._lock:
            self._db.execute("UPDATE missions SET status = ? WHERE id = ?", (status, mission_id))

    def mission(self, mission_id: str) -> dict[str, Any] | None:
        """{token_sha256, request, status, updated} of a mission, or None."""
        with self._lock:
            row = self._db.execute("SELECT token_sha256, request, status, COALESCE(updated, created) FROM missions "
                                   "WHERE id = ?", (mission_id,)).fetchone()
        if row is None:
            return None
        return {"token_sha256": row[0], "request": json.loads(row[1]), "status": row[2], "updated": float(row[3])}

    def updated(self, mission_id: str) -> float | None:
        """Time of the mission's last request (its creation if none), or None."""
        with self._lock:
            row = self._db.execute("SELECT COALESCE(updated, created) FROM missions WHERE id = ?",
                                   (mission_id,)).fetchone()
        return None if row is None else float(row[0])

    def event(self, mission_id: str, seq: int) -> dict[str, Any] | None:
        """Measurements request ``seq`` (1 = the first) of a mission: {request, decision}, or None."""
        with self._lock:
            row = self._db.execute("SELECT request, decision FROM events WHERE mission_id = ? AND seq = ?",
                                   (mission_id, seq)).fetchone()
        return None if row is None else {"request": json.loads(row[0]), "decision": json.loads(row[1])}

    def expire(self, idle_before: float) -> list[str]:
        """Mark open missions whose last request is older than ``idle_before`` (a time)
        'expired'; returns their ids."""
        with self._lock:
            rows = self._db.execute("SELECT id FROM missions WHERE status = 'open' AND COALESCE(updated, created) < ?",
                                    (idle_before,)).fetchall()
            self._db.executemany("UPDATE missions SET status = 'expired' WHERE id = ? AND status = 'open'", rows)
        return [row[0] for row in rows]

    def purge(self, ended_before: float) -> int:
        """Delete the rows (mission and log) of missions that ended (done, deleted or
        expired) with their last request before ``ended_before`` (a time); returns how many."""
        with self._lock:
            self._db.execute("BEGIN")
            try:
                ids = self._db.execute("SELECT id FROM missions WHERE status != 'open' AND "
                                       "COALESCE(updated, created) < ?", (ended_before,)).fetchall()
                self._db.executemany("DELETE FROM events WHERE mission_id = ?", ids)
                self._db.executemany("DELETE FROM missions WHERE id = ?", ids)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return len(ids)

    def events(self, mission_id: str) -> Iterator[dict[str, Any]]:
        """The mission's measurements requests in order."""
        with self._lock:
            rows = self._db.execute("SELECT request FROM events WHERE mission_id = ? ORDER BY seq",
                                    (mission_id,)).fetchall()
        for (request,) in rows:
            yield json.loads(request)

    def owned(self, token: str) -> list[str]:
        """Ids of the (not deleted) missions owned by ``token``."""
        with self._lock:
            rows = self._db.execute("SELECT id FROM missions WHERE token_sha256 = ? AND status != 'deleted'",
                                    (token_digest(token),)).fetchall()
        return [row[0] for row in rows]

    def count_open(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM missions WHERE status = 'open'").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()
            if self._lock_file is not None:
                self._lock_file.close()  # releases the state directory's lock
                self._lock_file = None


def _lock_state_dir(path: Path) -> Any:
    """An open lock file holding an exclusive lock on the state directory; StateDirInUse
    when another process holds it."""
    handle = open(path, "a+")
    if fcntl is None:  # pragma: no cover
        return handle
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.seek(0)
        owner = handle.read().strip() or "unknown"
        handle.close()
        raise StateDirInUse(f"state directory {path.parent} is in use by another process (pid {owner}); run one "
                            f"offripp serve (one uvicorn worker) per --state-dir") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle
