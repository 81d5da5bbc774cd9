"""Run-key claims and the store-opening lock: :class:`filelock.FileLock` with the old flock semantics."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from robustemg.experiment.config import RunKey
from robustemg.orchestration.claims import KeyClaims


def test_a_claim_excludes_another_driver_until_released(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    key = RunKey("cnn3d", "0", 1)
    with KeyClaims(uri, "1") as mine, KeyClaims(uri, "1") as theirs:
        assert mine.enabled and mine.claim(key, "abc")
        assert mine.claim(key, "abc")  # a claim held is held
        assert not theirs.claim(key, "abc")  # another holder (another open file) is refused
        assert theirs.holder(key, "abc") == f"pid {os.getpid()} on {socket.gethostname()}"
        assert theirs.claim(RunKey("cnn3d", "0", 2), "abc")  # other keys are free
        mine.release(key, "abc")
        assert theirs.claim(key, "abc")
    # Off SQLite a claim is a claim run in the store (no lock file): nothing is opened here.
    server = KeyClaims("http://127.0.0.1:5000", "1")
    assert server.enabled and server.runs and server.folder is None


def test_a_claim_dies_with_its_process(tmp_path):
    # Another process holds the claim until it exits (SIGKILL included: the kernel drops the lock).
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    code = ("import sys, time\nfrom robustemg.experiment.config import RunKey\nfrom robustemg.orchestration.claims import KeyClaims\n"
            f"c = KeyClaims({uri!r}, '1'); assert c.claim(RunKey('lda', '0', 1), 'h')\n"
            "print('held', flush=True); time.sleep(60)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert child.stdout.readline().strip() == "held"
        claims = KeyClaims(uri, "1")
        assert not claims.claim(RunKey("lda", "0", 1), "h")
        assert claims.holder(RunKey("lda", "0", 1), "h") == f"pid {child.pid} on {socket.gethostname()}"
        child.kill()
        child.wait(timeout=30)
        assert claims.claim(RunKey("lda", "0", 1), "h", wait=True)
        claims.close()
    finally:
        if child.poll() is None:
            child.kill()


def test_opening_a_read_only_store_goes_on_without_the_lock(tmp_path, monkeypatch):
    import filelock

    from robustemg.experiment.tracking import _file_lock

    with _file_lock(tmp_path / "x.lock"):  # held: another lock on the file times out
        with pytest.raises(filelock.Timeout):
            filelock.FileLock(tmp_path / "x.lock", thread_local=False).acquire(timeout=0)

    def denied(self, *args, **kwargs):  # what a read-only folder gives a non-root user
        raise PermissionError(13, "Permission denied", str(self.lock_file))

    monkeypatch.setattr(filelock.FileLock, "acquire", denied)
    ran = []
    with _file_lock(tmp_path / "ro" / "mlflow.db.lock"):
        ran.append(True)  # the store is opened (read) without the lock
    assert ran == [True]
