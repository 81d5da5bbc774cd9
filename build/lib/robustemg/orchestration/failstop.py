"""Stop a grid whose first runs all fail the same way.

Runs of one grid share their code, data folder and settings, so when the
first N runs fail with the same error the rest will too: :class:`FailureStreak`
watches the outcomes in order and says when to stop. Any success (or a
different error) before the N-th means the failures are particular to their
runs, and the grid goes on to the end.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

__all__ = ["DEFAULT_STOP_AFTER", "error_signature", "FailureStreak"]

#: Runs failing with the same error, from the first run on, that stop a grid.
DEFAULT_STOP_AFTER = 3

# Run-specific parts of an error line: file paths, hex run ids, numbers.
_VOLATILE = re.compile(r"(/[^\s:'\"]+)|\b[0-9a-f]{8,}\b|\b\d+(\.\d+)?\b")


def error_signature(error: str | None) -> str:
    """The last line of an error report with paths, ids and numbers blanked.

    ``DatabaseError: /d/s1.mat: file not found`` and ``... /d/s2.mat: ...``
    have one signature, so a missing folder is recognised across subjects.
    """
    lines = [line for line in (error or "").strip().splitlines() if line.strip()]
    return _VOLATILE.sub("#", lines[-1].strip()) if lines else ""


@dataclass
class FailureStreak:
    """Counts the leading runs that failed with one error signature.

    Parameters
    ----------
    limit : int
        Stop once this many runs, from the first run executed on, failed
        with the same signature; 0 never stops.
    """

    limit: int = DEFAULT_STOP_AFTER
    count: int = 0
    signature: str | None = None
    broken: bool = field(default=False)  # a success or another error ended the streak
    last_error: str = ""

    def __post_init__(self) -> None:
        if self.limit < 0:
            raise ValueError(f"limit = {self.limit}: expected 0 (never stop) or more")

    def add(self, status: str, error: str | None) -> bool:
        """Record one executed run's outcome; True when the grid should stop now."""
        if self.broken or self.limit == 0:
            return False
        if status != "FAILED":
            self.broken = True
            return False
        signature = error_signature(error)
        if self.signature is None:
            self.signature = signature
        elif signature != self.signature:
            self.broken = True
            return False
        self.count += 1
        lines = [line for line in (error or "").strip().splitlines() if line.strip()]
        self.last_error = lines[-1].strip() if lines else ""
        return self.count >= self.limit

    def message(self) -> str:
        """Why the grid stopped, in one line."""
        return (
            f"stopped after the first {self.count} runs all failed with the same error "
            f"({self.last_error}); fix it and rerun (finished runs are kept), or pass "
            "--stop-after 0 to run every key regardless"
        )
