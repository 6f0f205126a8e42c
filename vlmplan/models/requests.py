"""Requests to a model's service on reusable daemon threads, each bounded in wall time, and the
slots that bound how many of them the process has in flight (``trial_workers=auto``)."""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Callable, Iterator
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

_slots: threading.BoundedSemaphore | None = None  # in_flight_at_most's, while its block runs


@contextlib.contextmanager
def in_flight_at_most(n: int | None) -> Iterator[None]:
    """While the block runs, at most ``n`` requests of this process in flight, however many
    trial threads ask (``None``: no bound). A request takes a slot before it is sent and gives
    it back when it ends, also one left to end on its own past its deadline. A job under
    ``trial_workers=auto`` runs its trials in this (``run.py``); a process runs one job at a
    time, under any launcher."""
    global _slots
    previous = _slots
    _slots = None if n is None else threading.BoundedSemaphore(n)
    try:
        yield
    finally:
        _slots = previous


def request_slots() -> threading.BoundedSemaphore | None:
    """The slots of the :func:`in_flight_at_most` block running, if any."""
    return _slots


def completion_within(
    litellm: ModuleType,
    kwargs: dict[str, Any],
    seconds: float,
    ended: Callable[[], None] | None = None,
) -> Any:
    """``litellm.completion`` that returns within ``seconds`` in all (its own ``timeout`` bounds
    each wait for a byte, not the whole reply): a slower reply raises :class:`RequestDeadline`
    and its request is left to end on its own. ``ended`` runs when the request ends, whenever
    that is (the slot it held is given back)."""
    try:
        future = REQUESTS.submit(litellm.completion, kwargs)
    except BaseException:
        if ended is not None:
            ended()
        raise
    if ended is not None:
        future.add_done_callback(lambda _: ended())
    try:
        return future.result(timeout=max(0.0, seconds))
    except FutureTimeout:
        raise RequestDeadline(
            f"Timeout: no complete reply within {seconds:.1f} s (model.timeout)"
        ) from None
