"""Where the project's files go: the checkout's root, whatever directory a command runs in."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_repo_root_is_the_checkout_from_any_working_directory(tmp_path):
    # papermill runs the notebooks from notebooks/: the synthetic cache, the default store and
    # the scratch folders must still land at the root, not under the kernel's cwd.
    code = (
        "from robustemg.core.paths import repo_root\n"
        "from robustemg.sources.synthetic import synthetic_cache_folder\n"
        "print(repo_root()); print(synthetic_cache_folder({}))\n"
    )
    for cwd in (tmp_path, ROOT / "notebooks"):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             cwd=cwd, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT / "src")})
        assert out.stdout.splitlines() == [str(ROOT), str(ROOT / "data" / "synthetic")], (cwd, out.stdout)
