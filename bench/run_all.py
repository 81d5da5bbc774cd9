"""Run every benchmark script under bench/ in sequence and print all their figures (``make bench``).

Each script runs in its own Python process (so that one's peak memory or thread
settings cannot leak into the next), with the arguments below, under a time limit;
its output is printed as it finishes, then a summary of exit statuses and wall
times. Scripts found in bench/ that the table does not list run with no arguments.
bench/README.md lists what each script measures and holds reference figures.

    .venv/bin/python bench/run_all.py
    .venv/bin/python bench/run_all.py --only bench_protocol bench_latency
    .venv/bin/python bench/run_all.py --skip bench_grid_parallel bench_loader_memory
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

#: (script stem, arguments, time limit in s), in running order: the protocol, training, memory and latency figures first.
SCRIPTS: list[tuple[str, list[str], int]] = [
    ("bench_protocol", [], 400),
    ("bench_training", [], 400),
    ("bench_memory", [], 200),
    ("bench_latency", [], 200),
    ("bench_head_precision", ["--segments", "2"], 200),
    ("stream_faults", ["--quick"], 300),
    ("stream_monitor_cost", ["--steps", "100"], 300),
    ("bench_conv", [], 200),
    ("bench_models", ["--repeats", "1"], 300),
    ("bench_batch", [], 300),
    ("bench_dataset_memory", [], 300),
    ("bench_report", [], 300),
    ("synthetic_realism", ["--seeds", "0"], 400),
    ("bench_loader_memory", [], 600),
    ("bench_grid_parallel", [], 600),
]

#: Files under bench/ that are not benchmarks.
NOT_BENCHES = {"run_all", "common"}


def plan(only: list[str] | None, skip: list[str]) -> list[tuple[str, list[str], int]]:
    """The scripts to run: the table, then any other bench/*.py, filtered by --only/--skip."""
    listed = {name for name, _, _ in SCRIPTS}
    extra = sorted(
        p.stem for p in HERE.glob("*.py") if p.stem not in listed and p.stem not in NOT_BENCHES
    )
    scripts = [entry for entry in SCRIPTS if (HERE / f"{entry[0]}.py").is_file()]
    scripts += [(name, [], 600) for name in extra]
    known = {name for name, _, _ in scripts}
    for name in [*(only or []), *skip]:
        if name not in known:
            raise SystemExit(f"run_all: no bench script {name!r}; expected one of {sorted(known)}")
    return [e for e in scripts if (only is None or e[0] in only) and e[0] not in skip]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these scripts")
    parser.add_argument("--skip", nargs="+", metavar="NAME", default=[], help="skip these")
    args = parser.parse_args()
    scripts = plan(args.only, args.skip)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    results = []
    started = time.perf_counter()
    for name, script_args, limit_s in scripts:
        command = [sys.executable, str(HERE / f"{name}.py"), *script_args]
        print(f"\n=== {name} {' '.join(script_args)}".rstrip(), flush=True)
        t0 = time.perf_counter()
        try:
            done = subprocess.run(
                command, capture_output=True, text=True, timeout=limit_s, env=env, cwd=HERE.parent
            )
            status, output = done.returncode, done.stdout + done.stderr
        except subprocess.TimeoutExpired as err:
            status = "timeout"
            output = (
                (err.stdout or b"").decode() if isinstance(err.stdout, bytes) else err.stdout or ""
            )
            output += f"\n(stopped after the {limit_s} s limit)"
        elapsed = time.perf_counter() - t0
        print(output.rstrip(), flush=True)
        results.append((name, status, elapsed))
    print(f"\n=== summary ({(time.perf_counter() - started) / 60:.1f} min)")
    for name, status, elapsed in results:
        print(f"  {name:24s} {'ok' if status == 0 else f'FAILED ({status})':14s} {elapsed:7.1f} s")
    return 0 if all(status == 0 for _, status, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
