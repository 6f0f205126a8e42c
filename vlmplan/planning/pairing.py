"""The OL -> CL pairing of ``protocol.md``: every planner of a task and model starts, on each
initial condition, from the same first answer, asked once and shared.

The answers live in one SQLite file (``first_answers.sqlite`` in ``cache.dir``) that every job
of every sweep on the machine reads, whether the response cache is on or off and whatever the
renderer: the first planner to reach an initial condition asks the model, the others reuse its
answer. A byte-range lock per answer keeps two processes from asking at once. An empty answer
is not stored (a rerun must ask again).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import os
import random
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from vlmplan.models.base import Reply
from vlmplan.models.cache import connect

log = logging.getLogger(__name__)
_LOCK_SLOTS = 1 << 20  # byte offsets for the per-answer locks (a clash only serialises two asks)

SCHEMA = """
CREATE TABLE IF NOT EXISTS first_answers (
    key TEXT PRIMARY KEY,
    source TEXT NOT NULL,
    reply TEXT NOT NULL,
    created REAL NOT NULL
)
"""


def _lock_byte(handle: Any, offset: int) -> None:
    """Wait for the byte's lock. The kernel refuses a wait it takes for a deadlock (EDEADLK) when
    two processes each hold a byte the other waits for; with threads they are different trials
    that each end their ask and release, so it is no deadlock: wait a moment and ask again (the
    1,200-trial dry run of docs/performance.md met it once: a trial recorded as an internal
    error)."""
    while True:
        try:
            fcntl.lockf(handle, fcntl.LOCK_EX, 1, offset, os.SEEK_SET)
            return
        except OSError as err:
            if err.errno != errno.EDEADLK:
                raise
            time.sleep(random.uniform(0.01, 0.1))


def answer_key(pair_key: str, trial: int, prompt: str) -> str:
    """One first answer per task and model (``Scenario.pair_key``), initial condition and
    prompt text (images are left out: renderers differ in their bytes, not in the scene)."""
    blob = json.dumps({"pair": pair_key, "trial": trial, "prompt": prompt}, sort_keys=True)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


class FirstAnswers:
    """Ask a first query once per answer key; every later asker gets the stored answer."""

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / "first_answers.sqlite"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock_file = open(str(self.path) + ".lock", "a+b")  # noqa: SIM115 (held for life)
        self._threads: dict[int, threading.Lock] = {}
        self._threads_lock = threading.Lock()
        with self._locked("schema"), self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.execute(SCHEMA)

    def close(self) -> None:
        self._lock_file.close()

    def _connect(self) -> contextlib.AbstractContextManager[sqlite3.Connection]:
        return connect(self.path)

    @contextlib.contextmanager
    def _locked(self, key: str) -> Iterator[None]:
        """Held by one thread of one process at a time. POSIX record locks belong to the
        process, so threads also take a lock of their own, one per byte offset (two keys on one
        offset would otherwise share the process's lock, and one's release free the other)."""
        offset = int(hashlib.sha256(key.encode()).hexdigest()[:8], 16) % _LOCK_SLOTS
        with self._threads_lock:
            thread_lock = self._threads.setdefault(offset, threading.Lock())
        with thread_lock:
            _lock_byte(self._lock_file, offset)
            try:
                yield
            finally:
                fcntl.lockf(self._lock_file, fcntl.LOCK_UN, 1, offset, os.SEEK_SET)

    def _get(self, key: str) -> tuple[str, dict] | None:
        with self._connect() as db:
            row = db.execute(
                "SELECT source, reply FROM first_answers WHERE key = ?", (key,)
            ).fetchone()
        return (row[0], json.loads(row[1])) if row else None

    def answer(self, key: str, source: str, ask: Callable[[], Reply]) -> tuple[Reply, str | None]:
        """The stored answer and the trial it came from, or ``ask()``'s fresh answer (stored
        under ``source``) and None. A failing ``ask`` stores nothing."""
        with self._locked(key):
            stored = self._get(key)
            if stored is not None:
                origin, r = stored
                reply = Reply(
                    r["text"],
                    r["prompt_tokens"],
                    r["completion_tokens"],
                    0.0,  # paid for once, by the trial that asked
                    True,
                    0.0,
                    finish_reason=r.get("finish_reason"),
                )
                return reply, origin
            reply = ask()
            if not reply.text.strip():
                return reply, None  # an empty answer is never stored: the next asker asks again
            value = {
                "text": reply.text,
                "prompt_tokens": reply.prompt_tokens,
                "completion_tokens": reply.completion_tokens,
                "cost_usd": reply.cost_usd,
                "finish_reason": reply.finish_reason,
            }
            with self._connect() as db:
                db.execute(
                    "INSERT OR IGNORE INTO first_answers (key, source, reply, created) "
                    "VALUES (?, ?, ?, ?)",
                    (key, source, json.dumps(value), time.time()),
                )
            return reply, None
