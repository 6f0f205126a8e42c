"""A persistent response cache shared by parallel processes: SQLite in WAL mode.

Keyed by the model string, the endpoint and the full request, images included (sha256 of the
canonical JSON). Used only at temperature 0, where a response is a function of the request.
This is what makes every closed-loop planner start from open loop's very response.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS responses (
    key TEXT PRIMARY KEY,
    model TEXT NOT NULL,
    response TEXT NOT NULL,
    created REAL NOT NULL
)
"""


def request_key(model: str, endpoint: str | None, request: dict[str, Any]) -> str:
    blob = json.dumps(
        {"model": model, "endpoint": endpoint or "", "request": request}, sort_keys=True
    )
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


class ResponseCache:
    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / "responses.sqlite"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.execute(SCHEMA)

    def _connect(self) -> sqlite3.Connection:
        # A generous busy timeout: many workers may write at once; WAL lets readers continue.
        return sqlite3.connect(self.path, timeout=60.0, isolation_level=None)

    def get(self, key: str) -> dict[str, Any] | None:
        with self._connect() as db:
            row = db.execute("SELECT response FROM responses WHERE key = ?", (key,)).fetchone()
        return json.loads(row[0]) if row else None

    def put(self, key: str, model: str, response: dict[str, Any]) -> None:
        """First writer wins: two workers that raced on one request keep one answer."""
        with self._connect() as db:
            db.execute(
                "INSERT OR IGNORE INTO responses (key, model, response, created) VALUES (?, ?, ?, ?)",
                (key, model, json.dumps(response), time.time()),
            )

    def __len__(self) -> int:
        with self._connect() as db:
            return int(db.execute("SELECT COUNT(*) FROM responses").fetchone()[0])
