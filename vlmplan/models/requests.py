"""Requests to a model's service on reusable daemon threads, each bounded in wall time."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from types import ModuleType
from typing import Any


class RequestDeadline(Exception):
    """No complete reply within ``model.timeout`` (retried like a time-out)."""


class RequestThreads:
    """Daemon threads that send requests, reused from request to request (a thread per request
    would give the allocator a new arena each time, and the process would grow), and never
    holding up the process's exit (a request past its deadline is left to end on its own)."""

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._idle = 0

    def submit(self, fn: Callable[..., Any], kwargs: dict[str, Any]) -> Future:
        future: Future = Future()
        with self._lock:
            if self._idle:
                self._idle -= 1
            else:
                threading.Thread(target=self._work, name="model-request", daemon=True).start()
        self._queue.put((future, fn, kwargs))
        return future

    def _work(self) -> None:
        while True:
            future, fn, kwargs = self._queue.get()
            if not future.set_running_or_notify_cancel():
                with self._lock:
                    self._idle += 1
                continue
            try:
                result, error = fn(**kwargs), None
            except BaseException as err:  # handed to the caller
                result, error = None, err
            with self._lock:  # idle before the caller learns the outcome: its next request
                self._idle += 1  # reuses this thread instead of starting one more
            if error is None:
                future.set_result(result)
            else:
                future.set_exception(error)


REQUESTS = RequestThreads()


def completion_within(litellm: ModuleType, kwargs: dict[str, Any], seconds: float) -> Any:
    """``litellm.completion`` that returns within ``seconds`` in all (its own ``timeout`` bounds
    each wait for a byte, not the whole reply): a slower reply raises :class:`RequestDeadline`
    and its request is left to end on its own."""
    future = REQUESTS.submit(litellm.completion, kwargs)
    try:
        return future.result(timeout=max(0.0, seconds))
    except FutureTimeout:
        raise RequestDeadline(
            f"Timeout: no complete reply within {seconds:.1f} s (model.timeout)"
        ) from None
