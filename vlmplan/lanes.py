"""How many jobs of a sweep run at once, and what that leaves each job.

A sweep's default launcher (``conf/hydra/launcher/parallel.yaml``) is hydra-joblib-launcher
with ``n_jobs: ${vlmplan.jobs:}``: one process per usable core, and at most one per
:data:`PROCESS_MEMORY_BYTES` of the machine's memory (a job that sends both views of 16 trials
at once peaks near 3 GB). ``hydra/launcher=basic`` runs the jobs one after another in one
process; ``hydra.launcher.n_jobs=N`` sets the count.

Under ``trial_workers=auto`` the jobs that run side by side on this machine share
``model.max_concurrency``: each job keeps ``min(trials, max_concurrency)`` trial threads, and
at most ``max_concurrency // lanes`` of its requests are in flight (at least one;
``config.auto_in_flight``), so the requests this machine sends one endpoint at once stay
within the limit whatever the launcher. Launchers that place jobs on other machines (SLURM, Ray) leave each job
the whole limit: their jobs' count here says nothing about where they run.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

# What one job's process may take at its peak: both views of 16 trials in flight, each trial
# thread with its own copy of the scene (measured: 5.8 GB for two such processes).
PROCESS_MEMORY_BYTES = 3 * 2**30
_CGROUP = Path("/sys/fs/cgroup")


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity, within a cgroup's CPU quota."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    quota = _cgroup_value("cpu.max")
    if quota is not None:
        limit, _, period = quota.partition(" ")
        if limit.isdigit() and period.isdigit() and int(period) > 0:
            cores = min(cores or 1, max(1, int(limit) // int(period)))
    return max(1, cores or 1)


def usable_memory() -> int | None:
    """The machine's memory in bytes, within a cgroup's limit; None where neither is known."""
    try:
        total: int | None = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = None
    limit = _cgroup_value("memory.max")
    if limit is not None and limit.isdigit():
        total = min(total, int(limit)) if total else int(limit)
    return total


def default_jobs() -> int:
    """``${vlmplan.jobs:}``: one process per usable core, at most one per
    :data:`PROCESS_MEMORY_BYTES` of memory, at least one. The machine's total, not what is free
    at this moment: a sweep's launcher and each job it runs work the same count out."""
    memory = usable_memory()
    by_memory = max(1, memory // PROCESS_MEMORY_BYTES) if memory else usable_cores()
    return max(1, min(usable_cores(), by_memory))


def launcher_lanes(hydra_cfg: Any) -> tuple[int, str]:
    """How many jobs the sweep's launcher runs at once, and how that was decided."""
    launcher = hydra_cfg.launcher
    target = str(launcher.get("_target_", ""))
    if "joblib" in target.lower():
        n = int(launcher.get("n_jobs", -1) or -1)
        cpus = os.cpu_count() or 1
        return (n if n > 0 else max(1, cpus + 1 + n)), f"joblib, n_jobs={n}"
    if "submitit" in target.lower():
        return int(launcher.get("array_parallelism", 256)), "submitit, array_parallelism"
    if "ray" in target.lower():
        return 10**6, "Ray: every job at once (the cluster's size is not known here)"
    return 1, "one job after another (Hydra's basic launcher)"


def local_lanes() -> int:
    """How many jobs of this job's sweep run at once on this machine: the joblib launcher's
    processes in a sweep (``-m``), else one (a single run; a launcher whose jobs run elsewhere;
    no Hydra at all, as in a test that builds a config itself)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return 1
    hydra_cfg = HydraConfig.get()
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return 1
    target = str(hydra_cfg.launcher.get("_target_", "")).lower()
    return launcher_lanes(hydra_cfg)[0] if "joblib" in target else 1


def register_resolver() -> None:
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("vlmplan.jobs", default_jobs, use_cache=True, replace=True)


def _cgroup_value(name: str) -> str | None:
    try:
        return (_CGROUP / name).read_text().strip()
    except OSError:
        return None
