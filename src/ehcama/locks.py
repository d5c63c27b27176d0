"""One writer per directory: an exclusive OS lock that lives exactly as long as its process.

Training, resuming, a trial and an experiment driver each hold the lock of the directory they
write (``.lock`` inside it) for as long as they write it. A second writer is refused with one
line that names the directory and the holder (process id and host), before it changes anything;
readers (``ehcama evaluate``, ``ehcama plot``) take no lock: every file they read is replaced
atomically (:mod:`ehcama.io`), so they see the old file or the new one, never half of one.

The lock is ``flock(2)`` on the ``.lock`` file, so the kernel releases it when the holding process
ends in any way, SIGKILL and power loss included: there is never a stale lock to clean up, and
the ``.lock`` file left behind is only the place the next holder locks (never delete it while a
run may hold it: a process that then created a new one would lock another file). The holder
writes its process id and host into the file, for the message of the one it refuses.

Written on ``fcntl`` directly because the ``filelock`` package, the well-kept choice for a plain
lock, does not report who holds a lock (and its Unix lock truncates the file on every attempt, so
the holder's id cannot live in it); the lock itself is the same ``flock`` call.

Network file systems: on Linux, ``flock`` on NFS is carried out as a POSIX byte-range lock by the
server (NFSv4, or NFSv3 with its lock manager), so it excludes writers on other machines as well;
a crashed client's lock is released by the server when its lease expires (about 90 s on NFSv4).
A file system mounted with ``nolock`` (or ``local_lock=flock``) keeps the lock on each machine:
there, two machines can both take it, and only one driver per directory must be run by hand.
Shared file systems other than NFS (Lustre, GPFS, CephFS) give the same guarantee only when
mounted with their lock support on (for Lustre: ``flock``, not ``localflock``).

A forked child shares its parent's lock (``multiprocessing`` with fork); the lock file is opened
close-on-exec, so processes started by ``subprocess`` (Ray's daemons among them) never hold it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import time
from pathlib import Path
from types import TracebackType
from typing import Any

log = logging.getLogger("ehcama.locks")

LOCK_NAME = ".lock"
"""Name of the lock file inside a locked directory."""


class DirectoryInUse(ValueError):
    """Another process holds the lock of a directory: one line naming it and its holder."""


class DirectoryLock:
    """The exclusive write lock of ``directory`` (which must exist).

    Args:
        directory: the directory written under the lock.
        what: what the directory is, for the messages ("run directory", "trial directory",
            "experiment directory").
        advice: what the refused user can do, appended to the message.

    Use as ``with DirectoryLock(d, "run directory").acquire(): ...``; :meth:`acquire` raises
    :class:`DirectoryInUse` when another process (or another lock object of this process)
    holds it.
    """

    def __init__(self, directory: Path, what: str = "directory", advice: str = "") -> None:
        self.directory = Path(directory)
        self.what = what
        self.advice = advice
        self._handle: Any = None

    @property
    def path(self) -> Path:
        return self.directory / LOCK_NAME

    @property
    def held(self) -> bool:
        return self._handle is not None

    def acquire(self, wait: float = 0.0, poll: float = 0.2) -> DirectoryLock:
        """Take the lock; with ``wait`` > 0 keep trying for that many seconds first.

        Raises:
            DirectoryInUse: the lock is held elsewhere (after ``wait`` seconds).
            ValueError: the lock file cannot be created (one line naming the directory).
        """
        if self._handle is not None:
            return self
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            raise ValueError(f"cannot write the {self.what} {self.directory}: {exc.strerror}") from None
        handle = os.fdopen(fd, "r+b", buffering=0)  # closed (and so unlocked) if this object is dropped
        deadline = time.monotonic() + max(0.0, wait)
        announced = False
        while True:
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    handle.close()
                    raise ValueError(f"cannot lock the {self.what} {self.directory}: {exc.strerror}") from None
            holder = self._holder(handle)
            if time.monotonic() >= deadline:
                handle.close()
                advice = f"; {self.advice}" if self.advice else ""
                raise DirectoryInUse(f"{self.what} {self.directory} is in use by {holder}{advice}") from None
            if not announced:
                log.info("%s %s is in use by %s; waiting up to %.0f s", self.what, self.directory, holder, wait)
                announced = True
            time.sleep(poll)
        me = json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode()
        os.ftruncate(handle.fileno(), 0)
        os.pwrite(handle.fileno(), me + b"\n", 0)
        self._handle = handle
        return self

    def release(self) -> None:
        """Give the lock up (a no-op when it is not held)."""
        handle, self._handle = self._handle, None
        if handle is None:
            return
        with contextlib.suppress(OSError):  # a full or read-only disk must not keep the lock
            os.ftruncate(handle.fileno(), 0)  # no holder any more; the next one writes itself
        handle.close()

    @staticmethod
    def _holder(handle: Any) -> str:
        """"process PID on host HOST" from the lock file; the holder writes it right after it
        locks, so an empty file is read again for a moment."""
        for _ in range(20):
            raw = os.pread(handle.fileno(), 4096, 0)
            try:
                data = json.loads(raw.decode()) if raw.strip() else None
            except (UnicodeDecodeError, json.JSONDecodeError):
                data = None
            if isinstance(data, dict) and "pid" in data:
                return f"process {data['pid']} on host {data.get('host', '?')}"
            time.sleep(0.05)
        return "another process"

    def __enter__(self) -> DirectoryLock:
        return self.acquire()

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.release()

