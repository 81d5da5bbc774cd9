"""Keep a child process (and its process group) from outliving the process that started it.

``python -I guard.py PARENT_PID [--remove PATH ...] -- COMMAND ...`` runs
COMMAND as its child and waits (run as a file, so it needs nothing but the
standard library and no ``PYTHONPATH``). The guard is meant to lead its own
process group (start it with ``start_new_session=True``); COMMAND and whatever
it forks stay in that group. When PARENT_PID is gone (the starter exited or
was killed, even with SIGKILL, which no handler sees), the guard ends the whole
group: SIGTERM, then SIGKILL for what is left, and removes the ``--remove``
files (a temporary log). Otherwise it exits with COMMAND's status, so the
starter sees a failed start as before. SIGTERM to the guard stops the group the
same way, letting COMMAND shut down gracefully first.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["guard_command", "main"]

# How often the parent is checked, and how long the group gets to stop after SIGTERM.
_POLL_S = 0.5
_STOP_WAIT_S = 10.0


def guard_command(parent_pid: int, command: Sequence[str], *, remove: Sequence[str] = ()) -> list[str]:
    """The argv that runs ``command`` under a guard watching ``parent_pid``."""
    argv = [sys.executable, "-I", str(Path(__file__).resolve()), str(int(parent_pid))]
    for path in remove:
        argv += ["--remove", str(path)]
    return [*argv, "--", *command]


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the guard dies (Linux; elsewhere a no-op)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _stop_group(child: subprocess.Popen) -> int:
    """SIGTERM to the group, wait for ``child``, SIGKILL what is left; returns its status."""
    group = os.getpgid(0)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the group signal reaches this process too
    try:
        os.killpg(group, signal.SIGTERM)
    except ProcessLookupError:
        pass
    try:
        status = child.wait(timeout=_STOP_WAIT_S)
    except subprocess.TimeoutExpired:
        child.kill()
        status = child.wait()
    try:
        os.killpg(group, signal.SIGKILL)  # leftovers (a worker that ignored SIGTERM); this process too
    except ProcessLookupError:
        pass
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """Run the guard; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv or argv.index("--") == len(argv) - 1:
        print("usage: guard.py PARENT_PID [--remove PATH ...] -- COMMAND ...", file=sys.stderr)
        return 2
    split = argv.index("--")
    parser = argparse.ArgumentParser(prog="guard.py")
    parser.add_argument("parent_pid", type=int)
    parser.add_argument("--remove", action="append", default=[], metavar="PATH")
    args = parser.parse_args(argv[:split])
    command = argv[split + 1:]

    stop_requested = []
    signal.signal(signal.SIGTERM, lambda signum, frame: stop_requested.append(signum))
    signal.signal(signal.SIGHUP, lambda signum, frame: stop_requested.append(signum))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the starter, which stops us
    child = subprocess.Popen(command, preexec_fn=_die_with_parent)
    while True:
        status = child.poll()
        if status is not None:
            return status
        if stop_requested:
            return _stop_group(child)
        if os.getppid() != args.parent_pid:  # re-parented: the starter is gone
            for path in args.remove:
                Path(path).unlink(missing_ok=True)
            return _stop_group(child)
        time.sleep(_POLL_S)


if __name__ == "__main__":
    raise SystemExit(main())
