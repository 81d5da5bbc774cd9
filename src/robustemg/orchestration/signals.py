"""Terminate signals handled like Ctrl-C: SIGTERM and SIGHUP become a :class:`Terminated` interrupt.

``timeout``, systemd, ``scancel``, ``docker stop`` and a closed SSH session stop
a job with SIGTERM or SIGHUP, whose default action ends Python at once: no
``finally`` runs, so runs stay RUNNING and servers and clusters outlive the
driver. :func:`terminate_as_interrupt` makes those signals raise
:class:`Terminated`, a :class:`KeyboardInterrupt`, so every path that already
cleans up after Ctrl-C (runs ended KILLED, server and cluster stopped) cleans
up after them too.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["TERMINATE_SIGNALS", "Terminated", "terminate_as_interrupt", "exit_status"]

#: Signals that stop a job the way Ctrl-C does (SIGINT keeps Python's own handler).
TERMINATE_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """A terminate signal arrived; ``signum`` says which.

    A subclass of KeyboardInterrupt, so code that handles Ctrl-C handles it.
    """

    def __init__(self, signum: int):
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = int(signum)


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Raise :class:`Terminated` in the main thread on SIGTERM or SIGHUP inside the block.

    Only the first signal raises: a second one while the cleanup runs is
    ignored, so the cleanup is not cut short (SIGKILL still ends the process).
    Outside the main thread (where Python cannot install handlers) the block
    runs unchanged. The previous handlers come back on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised: list[int] = []

    def handler(signum: int, frame: object) -> None:
        if raised:
            return
        raised.append(signum)
        raise Terminated(signum)

    previous = {sig: signal.signal(sig, handler) for sig in TERMINATE_SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def exit_status(interrupt: BaseException) -> int:
    """The shell's status for a process ended by this interrupt: 128 + signal number.

    130 for Ctrl-C (SIGINT), 143 for SIGTERM, 129 for SIGHUP.
    """
    signum = interrupt.signum if isinstance(interrupt, Terminated) else int(signal.SIGINT)
    return 128 + signum
