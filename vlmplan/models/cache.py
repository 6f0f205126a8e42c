"""A persistent response cache shared by parallel processes: SQLite in WAL mode.

Keyed by the model string, the endpoint and the full request, images included (sha256 of the
canonical JSON). Used only at temperature 0, where a response is a function of the request.
:class:`CachedModel` puts it in front of any model that keys its queries (``cache_key``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

from vlmplan.models.base import PlannerModel, Query, Reply
from vlmplan.store import file_lock, retry, sqlite_busy

T = TypeVar("T")
V = TypeVar("V")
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


def _busy(err: BaseException) -> bool:
    return isinstance(err, sqlite3.OperationalError) and sqlite_busy(err)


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
        """Run on a fresh connection; a lock that outlasts the busy timeout (or that SQLite
        reports at once, as when a reader must become a writer) is retried, for up to four
        busy timeouts in all."""

        def attempt() -> T:
            with self._connect() as db:
                return operation(db)

        return retry(
            "response cache",
            attempt,
            _busy,
            within_s=4 * BUSY_TIMEOUT_S,
            first_delay_s=0.05,
            max_delay_s=0.5,
        )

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


class CacheableModel(PlannerModel, Protocol):
    def cache_key(self, query: Query) -> str | None:
        """The key under which this query's answer may be kept; None: never from the cache
        (a sampled answer, say)."""


class CachedModel:
    """A model whose answer to a request is a function of the request, answered from the
    response cache when the same request was answered before (by any process of the sweep).
    The reply says ``cache_hit``, with the recorded tokens, no cost and no latency; an empty
    reply is never kept."""

    def __init__(self, model: CacheableModel, store: ResponseCache) -> None:
        self.model = model
        self.store = store
        self.id = model.id
        self.takes_images = model.takes_images

    def check_ready(self) -> None:
        self.model.check_ready()

    def describe(self) -> dict[str, str]:
        return self.model.describe()

    def complete(self, query: Query) -> Reply:
        key = self.model.cache_key(query)
        if key is None:
            return self.model.complete(query)
        hit = self.store.get(key)
        if hit is not None:
            return Reply(
                hit["text"],
                hit.get("prompt_tokens", 0),
                hit.get("completion_tokens", 0),
                0.0,
                True,
                0.0,
                finish_reason=hit.get("finish_reason"),
            )
        reply = self.model.complete(query)
        if reply.text:
            self.store.put(
                key,
                self.describe()["model_string"],
                {
                    "text": reply.text,
                    "prompt_tokens": reply.prompt_tokens,
                    "completion_tokens": reply.completion_tokens,
                    "cost_usd": reply.cost_usd,
                    "finish_reason": reply.finish_reason,
                },
            )
        return reply


def with_cache(model: PlannerModel, directory: str | Path) -> PlannerModel:
    """The model with the response cache in ``directory`` where it can use one: answers of a
    model that keys its queries come from the cache; a model that memoizes its own work shares
    it there. A model that does neither (a replay, the local model) opens no cache."""
    memoizes = callable(getattr(model, "keep_plans_in", None))
    keyed = callable(getattr(model, "cache_key", None))
    if not (memoizes or keyed):
        return model
    store = ResponseCache(directory)
    if memoizes:
        model.keep_plans_in(store)  # type: ignore[attr-defined]
    return CachedModel(model, store) if keyed else model  # type: ignore[arg-type]


class Memo(Generic[V]):
    """Values a model computed, by key: in this process, and in the response cache once one is
    given (:meth:`keep_in`), for the sweep's other processes. ``encode`` and ``decode`` turn a
    value into the JSON the cache stores and back; keys get ``prefix``."""

    def __init__(
        self,
        prefix: str,
        model: str,
        encode: Callable[[V], dict[str, Any]],
        decode: Callable[[dict[str, Any]], V],
    ) -> None:
        self.prefix, self.model, self.encode, self.decode = prefix, model, encode, decode
        self.store: ResponseCache | None = None
        self._values: dict[bytes, V] = {}
        self._lock = threading.Lock()

    def keep_in(self, store: ResponseCache) -> None:
        self.store = store

    def get(self, key: bytes) -> V | None:
        with self._lock:
            known = self._values.get(key)
        if known is None and self.store is not None:
            stored = self.store.get(self.prefix + key.hex())
            if stored is not None:
                known = self.decode(stored)
        return known

    def put_all(self, entries: list[tuple[bytes, V, bool]], persist: bool) -> None:
        """``(key, value, replace)`` each: in this process a value replaces the one known only
        where ``replace`` says; in the store the first value written stays. ``persist``: write
        them to the store too."""
        with self._lock:
            for key, value, replace in entries:
                if replace:
                    self._values[key] = value
                else:
                    self._values.setdefault(key, value)
        if self.store is not None and persist:
            for key, value, _ in entries:
                self.store.put(self.prefix + key.hex(), self.model, self.encode(value))
