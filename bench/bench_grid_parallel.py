"""Wall time of a grid run sequentially vs on a local Dask cluster, and lock errors.

Measures the wall time of the 4-run smoke grid (``params/smoke.yaml``,
the real run notebook) one run after another in-process vs with
``--workers 2`` (a LocalCluster of 2 single-threaded worker processes that log
through an ``mlflow server`` the driver starts on the SQLite store), and
whether concurrent logging raised any "database is locked". Each mode runs on
a fresh temporary SQLite store (never the project's ``mlruns/``). Prints:

- per mode: total wall time (what a user waits for, server and cluster start
  included), the runs' own durations, their statuses;
- the number of "database is locked" / "OperationalError" lines found in the
  server log and in every executed notebook of both modes.

    .venv/bin/python bench/bench_grid_parallel.py
    .venv/bin/python bench/bench_grid_parallel.py --grid params/smoke.yaml --workers 2 --modes parallel
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from pathlib import Path

from robustemg.core.paths import repo_root
from robustemg.experiment.config import load_grid
from robustemg.orchestration.cluster import run_grid_on_cluster
from robustemg.orchestration.local import run_grid

LOCK_PATTERNS = re.compile(r"database is locked|sqlite3\.OperationalError", re.IGNORECASE)


def count_lock_errors(folder: Path) -> dict[str, int]:
    """Lines matching :data:`LOCK_PATTERNS` per log or notebook file under ``folder``."""
    counts = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.suffix in (".log", ".ipynb", ".txt"):
            n = sum(1 for line in path.read_text(errors="replace").splitlines() if LOCK_PATTERNS.search(line))
            if n:
                counts[str(path.relative_to(folder))] = n
    return counts


def run_mode(grid_file: Path, mode: str, workers: int, folder: Path) -> dict:
    """Run the whole grid once in ``mode`` ("sequential" or "parallel") in ``folder``."""
    uri = f"sqlite:///{folder / 'store' / 'mlflow.db'}"
    grid = load_grid(grid_file)
    options = {"tracking_uri": uri, "output_root": folder / "outputs", "progress": False}
    start = time.perf_counter()
    if mode == "parallel":
        report = run_grid_on_cluster(grid, workers=workers, server_log=str(folder / "server.log"), **options)
    else:
        report = run_grid(grid, **options)
    wall_s = time.perf_counter() - start
    return {
        "wall_s": wall_s,
        "run_s": [o.duration_s for o in report.outcomes],
        "status": [o.status for o in report.outcomes],
        "keys": [o.key.name for o in report.outcomes],
        "errors": [o.error for o in report.outcomes if o.error],
        "locks": count_lock_errors(folder),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default=str(repo_root() / "params" / "smoke.yaml"), help="grid file")
    parser.add_argument("--workers", type=int, default=2, help="local Dask workers (default 2)")
    parser.add_argument("--modes", nargs="+", default=["sequential", "parallel"],
                        choices=["sequential", "parallel"])
    args = parser.parse_args()
    grid_file = Path(args.grid).resolve()
    n_runs = len(load_grid(grid_file).runs)
    print(f"grid {grid_file.name}: {n_runs} runs; parallel = --workers {args.workers}")
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench-grid-") as tmp:
        for mode in args.modes:
            folder = Path(tmp) / mode
            folder.mkdir()
            results[mode] = r = run_mode(grid_file, mode, args.workers, folder)
            runs = ", ".join(f"{k} {s} {t:.1f}s" for k, s, t in zip(r["keys"], r["status"], r["run_s"], strict=True))
            print(f"{mode:>10}: wall {r['wall_s']:.1f} s; sum of run times {sum(r['run_s']):.1f} s; {runs}")
            for error in r["errors"]:
                print(f"            error: {error.strip().splitlines()[-1]}")
            n_locks = sum(r["locks"].values())
            where = "; ".join(f"{f}: {n}" for f, n in r["locks"].items()) or "none"
            print(f"            'database is locked' / OperationalError lines: {n_locks} ({where})")
    if {"sequential", "parallel"} <= set(results):
        ratio = results["sequential"]["wall_s"] / results["parallel"]["wall_s"]
        print(f"speed-up sequential / parallel: {ratio:.2f}x")


if __name__ == "__main__":
    main()
