"""How long `grid FILE` takes to say "nothing to do" on a finished grid.

A temporary SQLite store is filled with one FINISHED run per key of the grid file
(the tags and ``param_hash`` a grid's child has, and a ``results/per_mask.csv``), so no
training runs; then ``python -m robustemg grid FILE --tracking-uri ...`` is timed as a
subprocess (interpreter start and imports included, as a user sees it), ``--repeat`` times; the
CPU time beside the wall time reads the same on a busy machine.

    PYTHONPATH=src .venv/bin/python bench/bench_rerun.py params/smoke.yaml
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_name  # noqa: E402


def fill_store(grid_file: str, uri: str) -> int:
    """One FINISHED run with a result per key of ``grid_file``; returns the number of runs."""
    from robustemg.experiment.config import load_grid, load_run_config
    from robustemg.experiment.tracking import get_or_create_experiment, make_client
    from robustemg.orchestration.standalone import standalone_run_tags

    grid = load_grid(grid_file)
    client = make_client(uri)
    experiment_id = get_or_create_experiment(grid.name, uri)
    with tempfile.TemporaryDirectory() as tmp:
        table = Path(tmp) / "per_mask.csv"
        for key in grid.runs:
            cfg = load_run_config(grid.path, model=key.model, augmentation=key.augmentation, subject=key.subject)
            run = client.create_run(experiment_id, run_name=key.name,
                                    tags=standalone_run_tags(cfg, grid.path, "run"))
            rows = [{"rate": r, "mask": m, "accuracy": 0.5, "n_windows": 10}
                    for r in cfg["evaluate"]["rates"] for m in range(3)]
            pd.DataFrame(rows).to_csv(table, index=False)
            client.log_artifact(run.info.run_id, str(table), artifact_path="results")
            client.set_terminated(run.info.run_id)
    return len(grid.runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", nargs="?", default="params/smoke.yaml")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="robustemg-rerun-") as tmp:
        uri = f"sqlite:///{tmp}/mlflow.db"
        n = fill_store(args.file, uri)
        print(f"{args.file}: {n} finished runs in a temporary store; machine: {cpu_name()}, "
              f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
        for i in range(args.repeat):
            start, before = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
            done = subprocess.run([sys.executable, "-m", "robustemg", "grid", args.file, "--tracking-uri", uri],
                                  capture_output=True, text=True)
            seconds = time.perf_counter() - start
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            # CPU time of the command: what it costs whatever else the machine is doing.
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            answer = next((line for line in done.stdout.splitlines() if "nothing to run" in line), "(no answer)")
            print(f"  try {i + 1}: {seconds:.1f} s wall, {cpu:.1f} s CPU, exit {done.returncode}: {answer.strip()}")


if __name__ == "__main__":
    main()
