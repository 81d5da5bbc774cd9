"""Run-key claims: a lock file per key beside a SQLite store, held while a driver runs the key.

Two drivers started on one store would otherwise both run every key. Before a
driver runs a key it takes an exclusive lock (:class:`filelock.FileLock`: ``flock``
on POSIX, ``msvcrt.locking`` on Windows) on
``<store folder>/claims/<experiment id>/<key>-<param hash>.lock`` and keeps it
until the key's run has ended. The kernel releases the lock when the process
ends, however it ends (SIGKILL included), so a claim never outlives its
driver. A second driver that finds a key claimed skips it for now and waits
for it after its other keys; it then finds the run the first driver finished
and reuses it. Stores other than SQLite (a tracking server, a database URL)
get no claims: their drivers may run on other machines, which a local lock
file cannot see.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

from filelock import FileLock, Timeout

from ..config import RunKey
from ..tracking import safe_name, sqlite_db_path

__all__ = ["KeyClaims"]


class KeyClaims:
    """The claims of one driver on one experiment; a context manager that releases them all.

    Parameters
    ----------
    tracking_uri : str
        A ``sqlite:///`` URI gets claims; any other URI makes every claim succeed.
    experiment_id : str
    """

    def __init__(self, tracking_uri: str, experiment_id: str):
        db = sqlite_db_path(tracking_uri)
        self.folder = None if db is None else db.parent / "claims" / safe_name(experiment_id)
        self._held: dict[str, FileLock] = {}

    @property
    def enabled(self) -> bool:
        """Whether claims are real locks (a SQLite store)."""
        return self.folder is not None

    def _path(self, key: RunKey, param_hash: str) -> Path:
        assert self.folder is not None
        return self.folder / f"{safe_name(key.name)}-{param_hash}.lock"

    def claim(self, key: RunKey, param_hash: str, *, wait: bool = False) -> bool:
        """Take the claim of ``key``; False if another process holds it (only without ``wait``).

        With ``wait`` the call blocks until the holder releases it (a signal
        handler that raises, such as Ctrl-C, still interrupts the wait).
        """
        if self.folder is None:
            return True
        name = f"{key.name}-{param_hash}"
        if name in self._held:
            return True
        self.folder.mkdir(parents=True, exist_ok=True)
        # Not thread-local: a driver may release from another thread than it claimed in.
        # The holder is written once locked, for holder() (filelock keeps what a holder wrote).
        lock = FileLock(self._path(key, param_hash), mode=0o644, thread_local=False, on_acquired=_write_holder)
        try:
            # A blocking wait polls, so a signal handler that raises (Ctrl-C) interrupts it.
            lock.acquire(blocking=wait)
        except Timeout:
            return False
        self._held[name] = lock
        return True

    def holder(self, key: RunKey, param_hash: str) -> str:
        """Who holds the claim, as its holder wrote it (``pid N on HOST``), or ``another driver``."""
        if self.folder is None:
            return "nobody"
        try:
            text = self._path(key, param_hash).read_text().strip()
        except OSError:
            text = ""
        return text or "another driver"

    def release(self, key: RunKey, param_hash: str) -> None:
        """Give the claim of ``key`` back."""
        lock = self._held.pop(f"{key.name}-{param_hash}", None)
        if lock is not None:
            lock.release(force=True)

    def close(self) -> None:
        """Release every claim this object holds."""
        for lock in self._held.values():
            lock.release(force=True)
        self._held.clear()

    def __enter__(self) -> KeyClaims:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _write_holder(fd: int) -> None:
    """Write ``pid N on HOST`` into the lock file just taken (what :meth:`KeyClaims.holder` reads)."""
    os.ftruncate(fd, 0)
    os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode())
