"""The planning service's mission log in SQLite: every mission's request and every
measurements request, in order, so a restarted service rebuilds each open mission by
replaying them (the planners are deterministic given their seed, LSTM state included).

Schema::

    missions(id TEXT PRIMARY KEY, token_sha256 TEXT, request TEXT (JSON), status TEXT
             ('open' | 'done' | 'deleted'), created REAL)
    events(mission_id TEXT, seq INTEGER, request TEXT (JSON), decision TEXT (JSON),
           PRIMARY KEY (mission_id, seq))

A measurements request is written in the same transaction as the mission's new status,
after the decision was computed and before it is answered; the write-ahead log
(``journal_mode=WAL``) makes a committed row survive a SIGKILL of the service.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any, Iterator


def token_digest(token: str) -> str:
    """The stored form of a bearer token (the token itself is never stored)."""
    return hashlib.sha256(token.encode()).hexdigest()


class MissionStore:
    """Thread-safe access to ``state_dir/missions.sqlite``."""

    def __init__(self, state_dir: str | Path) -> None:
        self.path = Path(state_dir) / "missions.sqlite"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript("""
            CREATE TABLE IF NOT EXISTS missions (id TEXT PRIMARY KEY, token_sha256 TEXT NOT NULL,
                request TEXT NOT NULL, status TEXT NOT NULL, created REAL NOT NULL);
            CREATE TABLE IF NOT EXISTS events (mission_id TEXT NOT NULL, seq INTEGER NOT NULL,
                request TEXT NOT NULL, decision TEXT NOT NULL, PRIMARY KEY (mission_id, seq));
        """)

    def create(self, mission_id: str, token: str, request: dict[str, Any], status: str) -> None:
        with self._lock:
            self._db.execute("INSERT INTO missions VALUES (?, ?, ?, ?, ?)",
                             (mission_id, token_digest(token), json.dumps(request), status, time.time()))

    def append(self, mission_id: str, seq: int, request: dict[str, Any], decision: dict[str, Any],
               status: str) -> None:
        with self._lock:
            self._db.execute("BEGIN")
            try:
                self._db.execute("INSERT INTO events VALUES (?, ?, ?, ?)",
                                 (mission_id, seq, json.dumps(request), json.dumps(decision)))
                self._db.execute("UPDATE missions SET status = ? WHERE id = ?", (status, mission_id))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def set_status(self, mission_id: str, status: str) -> None:
        with self._lock:
            self._db.execute("UPDATE missions SET status = ? WHERE id = ?", (status, mission_id))

    def mission(self, mission_id: str) -> dict[str, Any] | None:
        """{token_sha256, request, status} of a mission, or None."""
        with self._lock:
            row = self._db.execute("SELECT token_sha256, request, status FROM missions WHERE id = ?",
                                   (mission_id,)).fetchone()
        if row is None:
            return None
        return {"token_sha256": row[0], "request": json.loads(row[1]), "status": row[2]}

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
