"""Run-key claims: held while a driver runs a key, so two drivers on one store run it once.

Two drivers started on one store would otherwise both run every key. Before a
driver runs a key it claims it, and keeps the claim until the key's run has
ended. A second driver that finds a key claimed skips it for now and waits for
it after its other keys; it then finds the run the first driver finished and
reuses it. There are two kinds of claim, by store:

- SQLite file: an exclusive lock (:class:`filelock.FileLock`: ``flock`` on POSIX,
  ``msvcrt.locking`` on Windows) on
  ``<store folder>/claims/<experiment id>/<key>-<param hash>.lock``. The kernel
  releases the lock when the process ends, however it ends (SIGKILL included),
  so a claim never outlives its driver.
- A tracking server or a database URL (drivers may be on other machines, which
  a local lock file cannot see): a *claim run* in the grid's experiment, tagged
  ``kind=claim`` and ``claim_key=<key>-<param hash>`` with the driver's identity.
  The oldest RUNNING claim run of a key (by start time, then run id: every driver
  computes the same order) holds it; a later claimant ends its own claim run and
  backs off, or with ``wait`` stays in line. Releasing ends the claim run and
  deletes it (it never shows in the runs table). A claim of a driver on this host
  that died is ignored (and the grid's stale sweep ends it); one of a driver on
  another host counts until it ends (``runs --close-stale`` on that host, or the UI).
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

from filelock import FileLock, Timeout

from ..experiment.config import RunKey
from ..experiment.tracking import (
    make_client,
    safe_name,
    search_all_runs,
    sqlite_db_path,
    store_operation,
)

__all__ = ["KeyClaims"]


class KeyClaims:
    """The claims of one driver on one experiment; a context manager that releases them all.

    Parameters
    ----------
    tracking_uri : str
        A ``sqlite:///`` URI gets lock files; any other store claim runs.
    experiment_id : str
    """

    #: Seconds between looks at the claim runs while waiting for a key (tracking-server claims).
    POLL_S = 2.0

    def __init__(self, tracking_uri: str, experiment_id: str):
        self.tracking_uri = tracking_uri
        self.experiment_id = experiment_id
        db = sqlite_db_path(tracking_uri)
        self.folder = None if db is None else db.parent / "claims" / safe_name(experiment_id)
        # Claim runs on a tracking server or database URL; none for a SQLite file (locks there).
        self.runs = db is None
        self._held: dict[str, FileLock] = {}
        self._claim_runs: dict[str, str] = {}  # claim name -> this driver's claim run id
        self._client = None

    @property
    def enabled(self) -> bool:
        """Whether claims work (lock files on a SQLite store, claim runs elsewhere)."""
        return self.folder is not None or self.runs

    def _path(self, key: RunKey, param_hash: str) -> Path:
        assert self.folder is not None
        return self.folder / f"{safe_name(key.name)}-{param_hash}.lock"

    def claim(self, key: RunKey, param_hash: str, *, wait: bool = False) -> bool:
        """Take the claim of ``key``; False if another process holds it (only without ``wait``).

        With ``wait`` the call blocks until the holder releases it (a signal
        handler that raises, such as Ctrl-C, still interrupts the wait).
        """
        if self.runs:
            return self._claim_run(key, param_hash, wait=wait)
        if self.folder is None:
            return True
        name = f"{key.name}-{param_hash}"
        if name in self._held:
            return True
        # The claim files live beside the store: a full, read-only or vanished store folder
        # fails here first, and is reported as the store failing (one line), not a traceback.
        with store_operation(self.tracking_uri, f"claim {key.name} (a lock file in {self.folder})"):
            self.folder.mkdir(parents=True, exist_ok=True)
            # Not thread-local: a driver may release from another thread than it claimed in.
            # The holder is written once locked, for holder() (filelock keeps what a holder wrote).
            lock = FileLock(
                self._path(key, param_hash), mode=0o644, thread_local=False, on_acquired=_write_holder
            )
            try:
                # A blocking wait polls, so a signal handler that raises (Ctrl-C) interrupts it.
                lock.acquire(blocking=wait)
            except Timeout:
                return False
        self._held[name] = lock
        return True

    # ------------------------------------------------------------------ claim runs

    def _mlflow(self):
        if self._client is None:
            self._client = make_client(self.tracking_uri)
        return self._client

    def _line(self, name: str) -> list:
        """The live RUNNING claim runs of ``name``, oldest first (the first one holds the key)."""
        from .stale import driver_state

        query = f"tags.kind = 'claim' and tags.claim_key = '{name}' and attributes.status = 'RUNNING'"
        runs = [r for r in search_all_runs(self._mlflow(), [self.experiment_id], query)
                if driver_state(r.data.tags) != "gone"]
        return sorted(runs, key=lambda r: (r.info.start_time or 0, r.info.run_id))

    def _claim_run(self, key: RunKey, param_hash: str, *, wait: bool) -> bool:
        from .stale import driver_tags

        name = f"{key.name}-{param_hash}"
        with store_operation(self.tracking_uri, f"claim {key.name} (a claim run)"):
            mine = self._claim_runs.get(name)
            if mine is None:
                tags = {"kind": "claim", "claim_key": name, "run_key": key.name, "param_hash": param_hash,
                        **driver_tags()}
                mine = self._mlflow().create_run(self.experiment_id, tags=tags,
                                                 run_name=f"claim {key.name}").info.run_id
                self._claim_runs[name] = mine
            while True:
                line = self._line(name)
                if not line or line[0].info.run_id == mine:
                    return True
                if not wait:
                    self._end_claim_run(name)  # back off: a later attempt queues afresh
                    return False
                time.sleep(self.POLL_S)

    def _end_claim_run(self, name: str) -> None:
        run_id = self._claim_runs.pop(name, None)
        if run_id is None:
            return
        try:
            self._mlflow().set_terminated(run_id, status="FINISHED")
            self._mlflow().delete_run(run_id)
        except Exception:  # the store fails: the claim ends with the stale sweep of the next grid
            pass

    def holder(self, key: RunKey, param_hash: str) -> str:
        """Who holds the claim, as its holder wrote it (``pid N on HOST``), or ``another driver``."""
        if self.runs:
            try:
                line = self._line(f"{key.name}-{param_hash}")
            except Exception:
                line = []
            tags = line[0].data.tags if line else {}
            return (f"pid {tags['driver_pid']} on {tags.get('driver_host', '?')} (claim run "
                    f"{line[0].info.run_id[:8]})" if tags.get("driver_pid") else "another driver")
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
        self._end_claim_run(f"{key.name}-{param_hash}")

    def close(self) -> None:
        """Release every claim this object holds."""
        for lock in self._held.values():
            lock.release(force=True)
        self._held.clear()
        for name in list(self._claim_runs):
            self._end_claim_run(name)

    def __enter__(self) -> KeyClaims:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _write_holder(fd: int) -> None:
    """Write ``pid N on HOST`` into the lock file just taken (what :meth:`KeyClaims.holder` reads)."""
    os.ftruncate(fd, 0)
    os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode())
