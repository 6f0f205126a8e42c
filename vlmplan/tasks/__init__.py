"""The task environments: each module registers one :class:`TaskSpec` under its id."""

from __future__ import annotations

import importlib

from vlmplan.registry import Registry
from vlmplan.tasks.spec import ObjectSpec, Receptacle, TaskSpec

TASKS: Registry[TaskSpec] = Registry("task")
_MODULES = ("cube_easy", "ycb_easy", "ycb_medium", "ycb_hard")


def register_task(spec: TaskSpec) -> TaskSpec:
    TASKS.register(spec.id)(spec)
    return spec


def _load_all() -> None:
    for name in _MODULES:
        importlib.import_module(f"vlmplan.tasks.{name}")


def get_task(task_id: str) -> TaskSpec:
    """The task registered as ``task_id``; an unknown id lists the known ones."""
    _load_all()
    return TASKS.get(task_id)


def task_ids() -> list[str]:
    _load_all()
    return TASKS.names()


__all__ = ["ObjectSpec", "Receptacle", "TaskSpec", "TASKS", "get_task", "register_task", "task_ids"]
