"""Small tools for the threads of one job (``trial_workers``): values built once per process,
and a writer thread the trial threads hand their records to."""

from __future__ import annotations

import functools
import queue
import threading
from collections.abc import Callable, Hashable
from typing import Any, ParamSpec, TypeVar

P = ParamSpec("P")
T = TypeVar("T")


def once(fn: Callable[P, T]) -> Callable[P, T]:
    """``functools.cache`` that builds each value once also when threads ask for it at the same
    time: the first caller builds it, the others wait for that value (with 16 trial threads
    starting together, a plain cache built a task's kinematic chain 16 times)."""
    values: dict[Hashable, T] = {}
    locks: dict[Hashable, threading.Lock] = {}
    guard = threading.Lock()

    @functools.wraps(fn)
    def cached(*args: P.args, **kwargs: P.kwargs) -> T:
        key = (args, tuple(sorted(kwargs.items())))
        try:
            return values[key]
        except KeyError:
            pass
        with guard:
            lock = locks.setdefault(key, threading.Lock())
        with lock:
            if key not in values:
                values[key] = fn(*args, **kwargs)
        return values[key]

    return cached


class Writer:
    """Threads that run ``write(*item)`` for each item handed over, in order: the threads
    that record a job's trials in MLflow (``tracking.Tracker``), as they finish.

    A trial thread hands its finished record over and goes on (its files are already on disk):
    with 16 trials finishing together, each waited for the others' records under one lock, and
    every store call of theirs competed with the trials' own work. One writer: the store's
    writes are serial anyway (four writers against ``mlflow server`` took twice as long, its
    SQLite behind it contended). A failure of the store is raised in the next trial that finishes
    and by :meth:`flush`; the trials after it are not recorded (their files stay on disk, and
    a rerun records them)."""

    def __init__(
        self, write: Callable[..., Any], threads: int = 1, name: str = "mlflow-writer"
    ) -> None:
        self._write = write
        self._queue: queue.Queue = queue.Queue()
        self.error: BaseException | None = None
        self._threads = [
            threading.Thread(target=self._serve, name=name, daemon=True) for _ in range(threads)
        ]
        for thread in self._threads:
            thread.start()

    def _serve(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self.error is None:
                    self._write(*item)
            except BaseException as err:
                self.error = err
            finally:
                self._queue.task_done()

    def submit(self, *item: Any) -> None:
        if self.error is not None:
            raise self.error
        self._queue.put(item)

    def flush(self) -> None:
        """Wait until every trial handed over is recorded; raise the store's failure, if any."""
        self._queue.join()
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        for _ in self._threads:
            self._queue.put(None)
        for thread in self._threads:
            thread.join()
