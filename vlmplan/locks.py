"""File locks between processes, and between the users of one machine.

- :func:`file_lock`: an exclusive ``flock`` on a file, created so that any user may lock it
  (0666), in a folder any user may create files in (1777, like ``/tmp``) where the lock folder
  is shared. A file that another user made read-only is still locked (``flock`` needs no write
  access). With ``remove=True`` the holder deletes the file on release, and a process that
  waited on a file that was deleted meanwhile takes the lock again on the file now at the path,
  so two processes never both believe they hold it.
- :func:`scenario_lock`: one process at a time runs a scenario of a store on this machine; the
  lock is keyed by the store's one spelling (:func:`vlmplan.uris.identity`), so
  ``http://127.0.0.1:5000`` and ``http://localhost:5000/`` are one lock.
- :func:`store_init_lock`: beside a SQLite database, while MLflow may be creating its schema.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import logging
import os
import socket
import stat
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from vlmplan.uris import identity, sqlite_path

log = logging.getLogger(__name__)
SHARED_DIR_MODE = 0o1777  # anyone may create; only a file's owner may delete it
LOCK_FILE_MODE = 0o666


def lock_dir() -> Path:
    """The machine's folder of scenario locks: ``VLMPLAN_LOCK_DIR``, else ``vlmplan-locks`` in
    the temporary folder, made shared (1777) by whoever creates it first."""
    folder = Path(
        os.environ.get("VLMPLAN_LOCK_DIR") or Path(tempfile.gettempdir()) / "vlmplan-locks"
    )
    _shared_folder(folder)
    return folder


def _shared_folder(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if (
            folder.stat().st_uid == os.getuid()
            and stat.S_IMODE(folder.stat().st_mode) != SHARED_DIR_MODE
        ):
            os.chmod(folder, SHARED_DIR_MODE)  # mkdir's mode is cut by the umask
    except PermissionError:
        pass  # made by another user: its mode is theirs to set (opening a lock says what fails)


def _open(path: Path) -> int:
    """A descriptor of ``path``, created 0666 whatever the umask; read-only where another user
    made it without write access for us (``flock`` works on it all the same)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, LOCK_FILE_MODE)
    except PermissionError:
        try:
            return os.open(path, os.O_RDONLY)
        except OSError as err:
            raise PermissionError(
                errno.EACCES,
                f"cannot create or open the lock file {path} (its folder is not writable by "
                f"this user: make it mode 1777, or set VLMPLAN_LOCK_DIR to a shared folder)",
            ) from err
    with contextlib.suppress(OSError):
        if os.fstat(fd).st_uid == os.getuid():
            os.fchmod(fd, LOCK_FILE_MODE)
    return fd


def _acquire(path: Path, waiting: str | None) -> int:
    """Lock the file at ``path``: the descriptor, once the lock is held on the file that is at
    the path now (not one its holder deleted while we waited)."""
    while True:
        fd = _open(path)
        try:
            _lock_now(fd)
        except BlockingIOError:
            if waiting:
                holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
                log.warning(waiting, holder or "another process")
                waiting = None  # said once
            fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # its holder deleted it on release: lock the one at the path now


def _lock_now(fd: int) -> None:
    """Lock ``fd`` without waiting, trying again for a moment: a job pruning left lock files
    (:func:`prune_left_locks`) holds each for microseconds, and a waiter must not report it as
    a job running the scenario."""
    for pause in (0.01, 0.05, None):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if pause is None:
                raise
            time.sleep(pause)


@contextlib.contextmanager
def file_lock(
    path: Path, note: str | None = None, waiting: str | None = None, remove: bool = False
) -> Iterator[None]:
    """An exclusive lock on ``path`` (created), held by one process at a time; ``note`` is
    written into the file while held (who holds it), ``waiting`` logged if another does;
    ``remove`` deletes the file on release (only its holder ever deletes it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = _acquire(path, waiting)
    writable = _writable(fd)
    try:
        if note is not None and writable:
            os.ftruncate(fd, 0)
            os.pwrite(fd, note.encode("utf-8", "replace"), 0)
        yield
    finally:
        try:
            if remove:
                with contextlib.suppress(OSError):  # another user's file in a sticky folder
                    path.unlink()
            elif note is not None and writable:
                os.ftruncate(fd, 0)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)


def _writable(fd: int) -> bool:
    return (fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_ACCMODE) in (os.O_RDWR, os.O_WRONLY)


def lock_path(uri: str, experiment: str, key: str) -> Path:
    """The scenario lock's file: one per (store, experiment, scenario), the store by its one
    spelling."""
    digest = hashlib.sha256(f"{identity(uri)}|{experiment}|{key}".encode()).hexdigest()[:24]
    return lock_dir() / f"{digest}.lock"


def scenario_lock(
    uri: str, experiment: str, key: str, label: str
) -> contextlib.AbstractContextManager[None]:
    """One process at a time runs a scenario of a store (on this machine): a second sweep of it
    waits, saying which process holds it, then finds the trials done. The file goes when the
    scenario's job ends, and the files of holders that were killed go with the next scenario
    lock taken (:func:`prune_left_locks`), so none is left per scenario."""
    path = lock_path(uri, experiment, key)
    prune_left_locks(path.parent, keep=path)
    return file_lock(
        path,
        note=f"process {os.getpid()} on {socket.gethostname()}",
        waiting=f"{label}: %s is running this scenario; waiting for it to finish",
        remove=True,
    )


PRUNE_AT_MOST = 256  # lock files looked at per scenario lock: a bounded cost per job


def prune_left_locks(folder: Path, keep: Path | None = None) -> int:
    """Delete the scenario lock files in ``folder`` that no process holds (their holder was
    killed before it could remove its own): each is locked first, without waiting, so it is
    deleted by the process holding it, as every lock file is; a held one, or another user's
    in a sticky folder, stays. How many went."""
    import re

    pruned = 0
    try:
        names = [n for n in os.listdir(folder) if re.fullmatch(r"[0-9a-f]{24}\.lock", n)]
    except OSError:
        return 0
    for name in names[:PRUNE_AT_MOST]:
        path = folder / name
        if keep is not None and path == keep:
            continue
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            continue  # gone already
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                path.unlink()
                pruned += 1
        except OSError:
            pass  # held (BlockingIOError), removed meanwhile, or not ours to delete
        finally:
            os.close(fd)  # releases the lock
    return pruned


@contextlib.contextmanager
def store_init_lock(uri: str) -> Iterator[None]:
    """Held while a SQLite store may be created: MLflow's migrations are not concurrent-safe,
    so processes take turns (a no-op for other stores). The lock file is beside the database
    file that SQLAlchemy opens."""
    path = sqlite_path(uri)
    if path is None:
        yield
        return
    with file_lock(path.with_name(path.name + ".lock")):
        yield
