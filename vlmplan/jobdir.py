"""Where a job writes: a folder of its own, and only the files it wrote.

Hydra's default folders carry the process id (``${vlmplan.pid:}``) and, in a sweep, the model's
label made safe for a file name (``${vlmplan.model_dir:}``), so two jobs started in the same
second never share one. A folder the user names (``hydra.run.dir``) stays as given: a job holds
a lock on it while it runs (:func:`job_folder`), and a job that finds it held by another live
job, or holding the records of another scenario or store (``.vlmplan-scenario`` names the
:class:`Claim` that wrote there), writes into a folder inside it (``job-<pid>-XXXX``: the one
its scenario wrote into before, else a fresh one), saying so. A rerun of the same scenario in
the same store writes where it wrote (its trials' files replaced by their newer records, whose
runs are the ones the store counts); a job uploads only the files it wrote.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import socket
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from vlmplan.records import write_atomic

log = logging.getLogger(__name__)
LOCK_NAME = ".vlmplan-job.lock"  # held (flock) by the live job writing into the folder
SCENARIO_NAME = ".vlmplan-scenario"  # the Claim whose records the folder holds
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


@dataclass(frozen=True)
class Claim:
    """Whose records a folder holds: a scenario's (its key) in a store (its one spelling and
    the experiment; ``untracked`` without tracking)."""

    scenario: str
    store: str

    def text(self) -> str:
        return f"{self.scenario}\n{self.store}"


@contextlib.contextmanager
def job_folder(out_dir: Path, claim: Claim | None = None) -> Iterator[Path]:
    """The folder this job writes into, locked for as long as the job runs: ``out_dir``, or a
    folder inside it when another live job holds it or it holds the records of another
    scenario or store than ``claim`` (the one a job of the same claim wrote into before, where
    free, else a fresh one)."""
    out_dir = Path(out_dir)
    with contextlib.ExitStack() as held:
        handle = _try_lock(out_dir)
        why = None
        if handle is None:
            why = f"is in use by another job ({_holder(out_dir)})"
        elif claim is not None and not _ours(out_dir, claim):
            handle.close()
            shown = (_claimed(out_dir) or "").replace("\n", " in ")
            why = f"holds the records of another scenario or store ({shown})"
        if why is not None:
            out_dir, handle = _inside(out_dir, claim)
            log.warning("%s %s: this job writes into %s", out_dir.parent, why, out_dir)
        held.enter_context(handle)
        if claim is not None and _marker(out_dir) != claim.text():
            # no claim file, or one from before claims named the store: this job's, whole
            write_atomic(out_dir / SCENARIO_NAME, claim.text() + "\n")
        yield out_dir


def _claimed(folder: Path) -> str | None:
    """Whose records ``folder`` holds: its ``.vlmplan-scenario``; else its ``scenario.json``'s
    scenario and store (the scenario alone for records from before claims); None if no job
    wrote there. A claim that cannot be read is nobody's (``unreadable``): the folder is left
    alone."""
    marker = _marker(folder)
    if marker is not None:
        return marker
    try:
        recorded = json.loads((folder / "scenario.json").read_bytes())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return "unreadable"
    if not isinstance(recorded, dict):
        return "unreadable"
    if "store" in recorded:  # recorded beside the claim since it names the store
        return Claim(str(recorded.get("scenario")), str(recorded["store"])).text()
    return str(recorded.get("scenario"))


def _marker(folder: Path) -> str | None:
    """The claim file's text: None where there is none, ``unreadable`` where it cannot be read
    (not UTF-8, a folder)."""
    try:
        return (folder / SCENARIO_NAME).read_bytes().decode("utf-8").strip() or None
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError):
        return "unreadable"


def _ours(folder: Path, claim: Claim) -> bool:
    """Whether ``folder`` is free for ``claim``'s records: no job wrote there, or one of the
    same claim did (of the same scenario, where its records predate claims naming the store:
    the job then writes the whole claim)."""
    held = _claimed(folder)
    return held is None or held in (claim.text(), claim.scenario)


def _inside(out_dir: Path, claim: Claim | None) -> tuple[Path, Any]:
    """A folder inside ``out_dir`` and its lock: the ``job-*`` folder of ``claim`` that no live
    job holds (a rerun finds its records where it left them), else a fresh one."""
    if claim is not None:
        for folder in sorted(out_dir.glob("job-*")):
            if folder.is_dir() and _claimed(folder) == claim.text():
                handle = _try_lock(folder)
                if handle is not None:
                    return folder, handle
    fresh = Path(tempfile.mkdtemp(prefix=f"job-{os.getpid()}-", dir=out_dir))
    os.chmod(fresh, 0o755)  # mkdtemp makes it private; records are for reading
    handle = _try_lock(fresh)
    assert handle is not None, f"a fresh folder {fresh} is locked"
    return fresh, handle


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
