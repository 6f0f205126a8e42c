"""Small tools for the threads of one job (``trial_workers``): values built once per process."""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Hashable
from typing import ParamSpec, TypeVar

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
