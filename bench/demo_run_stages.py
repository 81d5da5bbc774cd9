"""Where one demo run's compute goes: data, training, the dropout protocol, the fault protocol.

Runs :func:`robustemg.experiment.run.run_experiment`'s stages one by one, outside a
notebook (no kernel start, no MLflow), for each (model, augmentation) asked, with the
demo grid's settings (``params/demo.yaml`` by default) and ``--threads`` torch threads;
prints wall and CPU seconds per stage and the protocol's accuracies (so a change that
should not move numbers can be checked at a glance). What a grid run costs beyond these
is the kernel start, the imports, papermill and logging (the grid's own timings minus
these).

With ``--threads 1`` and ``--threads 2`` side by side it shows what two single-threaded
runs at once (``grid --workers 2``) can gain on a 2-core machine over one two-threaded run
at a time: the CPU seconds of a stage at 1 thread against its wall seconds at 2.

    PYTHONPATH=src .venv/bin/python bench/demo_run_stages.py
    PYTHONPATH=src .venv/bin/python bench/demo_run_stages.py --model capsnet3d --augmentation combined --threads 1
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line  # noqa: E402
from robustemg.experiment import run as experiment  # noqa: E402
from robustemg.experiment.config import load_run_config  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def stage(label: str, function, rows: list[tuple[str, float, float]]):
    """Run ``function`` and record its wall and CPU seconds (this process, all threads)."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = function()
    rows.append((label, time.perf_counter() - wall, time.process_time() - cpu))
    return result


def measure(cfg: dict) -> tuple[list[tuple[str, float, float]], str]:
    """The stages of one run: (label, wall s, CPU s) rows and the accuracies at 0/10/25/50/75 %."""
    rows: list[tuple[str, float, float]] = []
    run = stage("data", lambda: experiment.load_run_data(cfg), rows)
    banks = experiment.make_banks(cfg, run.n_grids)
    model = experiment.make_model(cfg, run)
    stage("train", lambda: experiment.train_model(cfg, run, model, banks, progress=False), rows)
    protocol = stage("dropout protocol", lambda: experiment.evaluate_model(cfg, run, model, banks, progress=False), rows)
    stage("fault protocol", lambda: experiment.run_faults(cfg, run, model, progress=False), rows)
    return rows, " / ".join(f"{a:.3f}" for _, a in sorted(protocol.accuracy_by_rate.items()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(REPO / "params" / "demo.yaml"))
    parser.add_argument("--model", action="append", help="repeatable; default cnn3d, capsnet3d, lda")
    parser.add_argument("--augmentation", default="combined")
    parser.add_argument("--subject", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(machine_line(args.threads))
    for model_name in args.model or ["cnn3d", "capsnet3d", "lda"]:
        cfg = load_run_config(args.params, model=model_name, augmentation=args.augmentation, subject=args.subject)
        cfg["train"]["num_threads"] = args.threads
        rows, accuracy = measure(cfg)
        print(f"\n{model_name}, augmentation {args.augmentation}: accuracy at 0/10/25/50/75 % {accuracy}")
        print(f"{'stage':<18} {'wall s':>8} {'CPU s':>8}")
        for label, wall, cpu in rows:
            print(f"{label:<18} {wall:8.1f} {cpu:8.1f}")
        print(f"{'total':<18} {sum(r[1] for r in rows):8.1f} {sum(r[2] for r in rows):8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
