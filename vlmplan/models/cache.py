"""A persistent response cache shared by parallel processes: SQLite in WAL mode.

Keyed by the model string, the endpoint and the full request, images included (sha256 of the
canonical JSON). Used only at temperature 0, where a response is a function of the request.
This is what makes every closed-loop planner start from open loop's very response.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import random
import sqlite3
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from vlmplan.store import file_lock, sqlite_busy

log = logging.getLogger(__name__)
T = TypeVar("T")
BUSY_TIMEOUT_S = 60.0

SCHEMA = """
CREATE TABLE IF NOT EXISTS responses (
    key TEXT PRIMARY KEY,
    model TEXT NOT NULL,
    response TEXT NOT NULL,
    created REAL NOT NULL
)
"""


@contextlib.contextmanager
def connect(path: Path) -> Iterator[sqlite3.Connection]:
    """A fresh autocommit connection to a SQLite file shared by processes. A generous busy
    timeout: many workers may write at once; WAL lets readers continue."""
    db = sqlite3.connect(path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
    try:
        yield db
    finally:
        db.close()


def request_key(model: str, endpoint: str | None, request: dict[str, Any]) -> str:
    blob = json.dumps(
        {"model": model, "endpoint": endpoint or "", "request": request}, sort_keys=True
    )
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


class ResponseCache:
    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / "responses.sqlite"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Switching a new database to WAL takes an exclusive lock that SQLite's busy handler
        # does not wait for: processes starting together create it one at a time.
        with file_lock(Path(str(self.path) + ".lock")):
            self._run(lambda db: (db.execute("PRAGMA journal_mode=WAL"), db.execute(SCHEMA)))

    def _connect(self) -> contextlib.AbstractContextManager[sqlite3.Connection]:
        return connect(self.path)

    def _run(self, operation: Callable[[sqlite3.Connection], T]) -> T:
        """Run on a fresh connection; a lock that outlasts the busy timeout is retried too."""
        deadline = time.monotonic() + 4 * BUSY_TIMEOUT_S
        while True:
            try:
                with self._connect() as db:
                    return operation(db)
            except sqlite3.OperationalError as err:
                if not sqlite_busy(err):
                    raise
                if time.monotonic() > deadline:
                    raise
                log.debug("response cache busy (%s); retrying", err)
                time.sleep(random.uniform(0.05, 0.5))

    def get(self, key: str) -> dict[str, Any] | None:
        row = self._run(
            lambda db: db.execute("SELECT response FROM responses WHERE key = ?", (key,)).fetchone()
        )
        return json.loads(row[0]) if row else None

    def put(self, key: str, model: str, response: dict[str, Any]) -> None:
        """First writer wins: two workers that raced on one request keep one answer."""
        values = (key, model, json.dumps(response), time.time())
        self._run(
            lambda db: db.execute(
                "INSERT OR IGNORE INTO responses (key, model, response, created) VALUES (?, ?, ?, ?)",
                values,
            )
        )

    def __len__(self) -> int:
        return int(self._run(lambda db: db.execute("SELECT COUNT(*) FROM responses").fetchone()[0]))
