"""A persistent response cache shared by parallel processes: a table of
:mod:`vlmplan.sqlite_table` (SQLite in WAL mode).

Keyed by the model string, the endpoint and the full request, images included (sha256 of the
canonical JSON). Used only at temperature 0, where a response is a function of the request.
:class:`CachedModel` puts it in front of any model that keys its queries (``cache_key``).
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar, runtime_checkable

from vlmplan.models.base import PlannerModel, Query, Reply
from vlmplan.sqlite_table import Layout, Row, SqliteTable

V = TypeVar("V")
RESPONSES = Layout(table="responses", label="model", value="response")


def request_key(model: str, endpoint: str | None, request: dict[str, Any]) -> str:
    blob = json.dumps(
        {"model": model, "endpoint": endpoint or "", "request": request}, sort_keys=True
    )
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


class ResponseCache:
    """``responses.sqlite`` in ``directory``: a JSON value per key, with the model string that
    wrote it; the first value written under a key stays."""

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / "responses.sqlite"
        self.table = SqliteTable(self.path, RESPONSES)

    def close(self) -> None:
        self.table.close()

    def get(self, key: str) -> dict[str, Any] | None:
        row = self.table.get(key)
        return row.value if row is not None else None

    def put(self, key: str, model: str, response: dict[str, Any]) -> None:
        """First writer wins: two workers that raced on one request keep one answer."""
        self.table.put(key, Row(model, response))

    def __len__(self) -> int:
        return len(self.table)


@runtime_checkable
class KeysQueries(Protocol):
    """A model whose answer to a query may be kept: it names the key."""

    def cache_key(self, query: Query) -> str | None:
        """The key under which this query's answer may be kept; None: never from the cache
        (a sampled answer, say)."""


@runtime_checkable
class MemoizesWork(Protocol):
    """A model that memoizes work of its own (the oracle's searched plans) and can share it
    through the response cache."""

    def keep_plans_in(self, store: ResponseCache) -> None: ...


class CacheableModel(PlannerModel, Protocol):
    """A planner model that keys its queries (:class:`KeysQueries`): what :class:`CachedModel`
    wraps."""

    def cache_key(self, query: Query) -> str | None: ...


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

    def warm_up(self) -> None:
        """The model's own (:func:`vlmplan.run.warm_up`): litellm's import, for one."""
        warm = getattr(self.model, "warm_up", None)
        if callable(warm):
            warm()

    def describe(self) -> dict[str, str]:
        return self.model.describe()

    def complete(self, query: Query) -> Reply:
        key = self.model.cache_key(query)
        if key is None:
            return self.model.complete(query)
        hit = self.store.get(key)
        if hit is not None:
            return Reply.from_dict(hit).reused()
        reply = self.model.complete(query)
        if reply.text:
            self.store.put(key, self.describe()["model_string"], reply.to_dict())
        return reply


def with_cache(model: PlannerModel, directory: str | Path) -> PlannerModel:
    """The model with the response cache in ``directory`` where it can use one: answers of a
    model that keys its queries come from the cache; a model that memoizes its own work shares
    it there. A model that does neither (a replay, the local model) opens no cache."""
    memoizes = isinstance(model, MemoizesWork)
    keyed = isinstance(model, KeysQueries)
    if not (memoizes or keyed):
        return model
    store = ResponseCache(directory)
    if isinstance(model, MemoizesWork):
        model.keep_plans_in(store)
    if isinstance(model, KeysQueries):
        return CachedModel(model, store)
    return model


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
