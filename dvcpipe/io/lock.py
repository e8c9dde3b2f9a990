"""One writer per output: an advisory lock file beside a result store.

Public surface
--------------
StoreLock(target)
    ``acquire()`` / ``release()`` (also a context manager): holds ``<target>.lock`` for
    this process, refuses a second writer with `InputError`, takes over a stale lock.
lock_path(target) -> Path
    Where the lock file of `target` lives.

Within one process the newest lock on a path wins: taking it closes the earlier holder
(whose store can then no longer write). A store left open by an exception that is still
referenced (a notebook's last traceback, ``pytest.raises``) would otherwise block every
rerun in the same session; two processes are still kept apart.

The lock file holds the owner's pid, host name and start time as JSON, and the owner holds
an ``flock`` on it for as long as it writes. The kernel drops that flock when the owner dies
however it dies, so a lock file whose flock is free is left over from a killed run: when its
pid is not alive on this host it is reported in one log line and taken over. A free lock
written by another host, or by a pid that is still alive here, is not guessed at: the
message says which file to delete once that run is known to be gone.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
import weakref
from pathlib import Path
from typing import Any

from dvcpipe.errors import InputError

try:
    import fcntl
except ImportError:  # not POSIX: fall back on the pid test alone
    fcntl = None

__all__ = ["StoreLock", "lock_path"]

log = logging.getLogger("dvcpipe.io")

# The locks this process holds, by lock-file path: a newer lock on a path closes the older.
_HELD: dict[tuple[int, str], weakref.ref] = {}
_HELD_GUARD = threading.Lock()


def lock_path(target: str | os.PathLike) -> Path:
    """The lock file of `target`: ``<target>.lock`` beside it.

    It lies outside a zarr directory, so replacing the directory keeps the lock.
    """
    target = Path(target)
    return target.with_name(target.name + ".lock")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    except OSError:
        return False
    return True


def _read_owner(fd: int) -> dict[str, Any] | None:
    os.lseek(fd, 0, os.SEEK_SET)
    raw = b""
    while chunk := os.read(fd, 65536):
        raw += chunk
    try:
        owner = json.loads(raw.decode())
    except (UnicodeDecodeError, ValueError):
        return None
    if not isinstance(owner, dict) or not isinstance(owner.get("pid"), int):
        return None
    return owner


def _describe(owner: dict[str, Any] | None) -> str:
    if owner is None:
        return "another process"
    return f"process {owner['pid']} (host {owner.get('host', '?')})"


def _release(fd: int, path: Path, pid: int) -> None:
    # A forked worker inherits the object; only the process that took the lock lets go.
    if os.getpid() != pid:
        return
    with contextlib.suppress(OSError):
        # Unlink while still holding the flock, so no one can lock the doomed inode.
        if os.fstat(fd).st_ino == os.stat(path).st_ino:
            path.unlink()
    with contextlib.suppress(OSError):
        os.close(fd)


class StoreLock:
    """An exclusive lock, between processes, on writing `target`.

    Parameters
    ----------
    target : path-like
        The store (``.zarr`` directory or ``.npz`` file) to be written.

    Notes
    -----
    Released by `release`, on leaving a ``with`` block (also on error), when the object is
    garbage collected, at interpreter exit, and when a newer `StoreLock` of the same
    process takes the same path. A killed process leaves its lock file behind; the next
    writer recognises it as stale.
    """

    def __init__(self, target: str | os.PathLike):
        self.target = Path(target)
        self.path = lock_path(self.target)
        self._finalizer: weakref.finalize | None = None
        self.took_over: dict[str, Any] | None = None  # the stale owner, if one was replaced

    @property
    def held(self) -> bool:
        """Whether this object holds the lock now."""
        return self._finalizer is not None and self._finalizer.alive

    def acquire(self) -> StoreLock:
        """Take the lock, or raise `InputError` naming the process that holds it."""
        if self.held:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        key = (os.getpid(), os.path.realpath(self.path))
        with _HELD_GUARD:
            earlier = _HELD.get(key)
            earlier = earlier() if earlier is not None else None
            if earlier is not None and earlier.held:
                log.info("%s: closing the earlier writer in this process", self.target)
                earlier.release()
            self._acquire()
            _HELD[key] = weakref.ref(self)
        return self

    def _acquire(self) -> None:
        for _ in range(20):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                got = self._try_lock(fd)
            except BaseException:
                os.close(fd)
                raise
            if got:
                return
            os.close(fd)  # the file was replaced under us: try the new one
        raise InputError(f"{self.target}: cannot take the lock {self.path} (it keeps "
                         "changing); is another run starting on the same output?")

    def _try_lock(self, fd: int) -> bool:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = _read_owner(fd)
                raise InputError(f"{self.target} is in use by {_describe(owner)}; wait for "
                                 "that run to finish, or write to another output") from None
        try:
            same_file = os.fstat(fd).st_ino == os.stat(self.path).st_ino
        except FileNotFoundError:
            same_file = False
        if not same_file:  # released (unlinked) between our open and our flock
            return False
        owner = _read_owner(fd)
        host = socket.gethostname()
        if owner is not None and owner["pid"] != os.getpid():
            if owner.get("host") != host:
                raise InputError(f"{self.target} is in use by {_describe(owner)}, on another "
                                 f"host; if that run is gone, delete {self.path}")
            alive = _pid_alive(owner["pid"])
            # With flock, a free lock means its writer is gone even if the pid now names an
            # unrelated process (pid reuse): a live writer holds its flock to the end.
            if alive and fcntl is None:
                raise InputError(f"{self.target} is in use by {_describe(owner)}; if that "
                                 f"run is gone, delete {self.path}")
            log.warning("%s: taking over the stale lock of %s, which is no longer running",
                        self.target, _describe(owner))
            self.took_over = owner
        record = {"pid": os.getpid(), "host": host,
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(record) + "\n").encode())
        os.fsync(fd)
        self._finalizer = weakref.finalize(self, _release, fd, self.path, os.getpid())
        return True

    def release(self) -> None:
        """Let go of the lock (remove the lock file). Safe to call more than once."""
        if self._finalizer is not None:
            self._finalizer()

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

