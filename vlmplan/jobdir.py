"""Where a job writes: a folder of its own, and only the files it wrote.

Hydra's default folders carry the process id (``${vlmplan.pid:}``) and, in a sweep, the model's
label made safe for a file name (``${vlmplan.model_dir:}``), so two jobs started in the same
second never share one. A folder the user names (``hydra.run.dir``) stays as given: a job holds
a lock on it while it runs (:func:`job_folder`), and a job that finds it held by another live
job, or holding the records of another scenario (``.vlmplan-scenario`` names the one that wrote
there), writes into a fresh folder inside it (``job-<pid>-XXXX``), saying so. A rerun of the
same scenario writes into the same folder (its trials' files replaced by their newer records,
whose runs are the ones the store counts); a job uploads only the files it wrote.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import logging
import os
import re
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)
LOCK_NAME = ".vlmplan-job.lock"  # held (flock) by the live job writing into the folder
SCENARIO_NAME = ".vlmplan-scenario"  # the key of the scenario whose records the folder holds
NAME_LIMIT = 60  # characters of a label kept in a folder name


def safe_name(text: str) -> str:
    """A folder-name part: letters, digits and ``_ . = + -`` only; where anything else was
    replaced (or the text was cut), 8 hex digits of its sha256 follow, so two texts never
    share a name."""
    safe = re.sub(r"[^A-Za-z0-9_.=+-]+", "-", text).strip("-.") or "x"
    if safe != text or len(safe) > NAME_LIMIT:
        safe = f"{safe[:NAME_LIMIT]}-{hashlib.sha256(text.encode('utf-8')).hexdigest()[:8]}"
    return safe


def process_id() -> str:
    """``${vlmplan.pid:}``: this process's id (cached by Hydra's config, so a sweep's launcher
    and its jobs agree on the sweep folder)."""
    return str(os.getpid())


def model_dir(*, _root_: DictConfig) -> str:
    """``${vlmplan.model_dir:}``: the job's model label (``noisy_oracle[swap_prob=1.0]``,
    ``openai/gpt-4o``) as a folder-name part; two models that differ in a setting differ here."""
    from vlmplan.scenario import model_label

    model = _root_.get("model")
    if not isinstance(model, DictConfig):  # a copy of the config without its model part
        return "model"
    data = OmegaConf.to_container(model, resolve=True)
    assert isinstance(data, dict)
    return safe_name(model_label({str(k): v for k, v in data.items()}))


def register_resolvers() -> None:
    """The resolvers ``conf/config.yaml``'s ``hydra:`` folders use (again: replaced)."""
    OmegaConf.register_new_resolver("vlmplan.pid", process_id, use_cache=True, replace=True)
    OmegaConf.register_new_resolver("vlmplan.model_dir", model_dir, replace=True)


@contextlib.contextmanager
def job_folder(out_dir: Path, scenario_key: str | None = None) -> Iterator[Path]:
    """The folder this job writes into, locked for as long as the job runs: ``out_dir``, or a
    fresh folder inside it when another live job holds it or it holds the records of a
    scenario other than ``scenario_key``."""
    out_dir = Path(out_dir)
    with contextlib.ExitStack() as held:
        handle = _try_lock(out_dir)
        other = _scenario_in(out_dir) if handle is not None else None
        if handle is None or (other is not None and other != scenario_key):
            if handle is not None:
                handle.close()
            why = (
                f"in use by another job ({_holder(out_dir)})"
                if handle is None
                else f"holds the records of another scenario ({other})"
            )
            fresh = Path(tempfile.mkdtemp(prefix=f"job-{os.getpid()}-", dir=out_dir))
            os.chmod(fresh, 0o755)  # mkdtemp makes it private; records are for reading
            log.warning("%s %s: this job writes into %s", out_dir, why, fresh)
            handle = _try_lock(fresh)
            assert handle is not None, f"a fresh folder {fresh} is locked"
            out_dir = fresh
        held.enter_context(handle)
        if scenario_key is not None and _scenario_in(out_dir) is None:
            (out_dir / SCENARIO_NAME).write_text(scenario_key + "\n", encoding="utf-8")
        yield out_dir


def _scenario_in(folder: Path) -> str | None:
    """The key of the scenario whose records ``folder`` holds, if a job wrote there."""
    try:
        return (folder / SCENARIO_NAME).read_text(encoding="utf-8").strip() or None
    except OSError:
        return None


def _try_lock(folder: Path) -> Any:
    """The folder's lock file, open and locked with the holder's id written in, or None when
    another process holds it."""
    folder.mkdir(parents=True, exist_ok=True)
    handle = open(folder / LOCK_NAME, "a+", encoding="utf-8")  # noqa: SIM115 (held by the caller)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        return None
    handle.seek(0)
    handle.truncate()
    handle.write(f"process {os.getpid()} on {socket.gethostname()}\n")
    handle.flush()
    return handle


def _holder(folder: Path) -> str:
    try:
        return (folder / LOCK_NAME).read_text(encoding="utf-8").strip() or "unknown"
    except OSError:
        return "unknown"
