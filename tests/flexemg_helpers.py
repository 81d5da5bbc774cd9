"""Where the tests find the real FlexEMG recordings: ``<repo>/../shared/real/flexemg``.

A worktree one level further down (``<work>/wt/NAME``) looks one more level up. The
tests that need the files skip, saying where they looked, when neither folder exists.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from robustemg.core.paths import repo_root

_RELATIVE = Path("shared") / "real" / "flexemg"


def flexemg_candidates() -> list[Path]:
    """The folders looked at, in order."""
    root = repo_root()
    return [root.parent / _RELATIVE, root.parent.parent / _RELATIVE]


def real_flexemg_folder() -> Path:
    """The first candidate that holds ``arraymap.mat``; skips the test when there is none."""
    for folder in flexemg_candidates():
        if (folder / "arraymap.mat").is_file():
            return folder
    pytest.skip(
        "the FlexEMG recordings are not here (looked in "
        + ", ".join(map(str, flexemg_candidates()))
        + "); fetch them with: python -m robustemg data fetch flexemg --dest <repo>/../shared/real/flexemg"
    )
