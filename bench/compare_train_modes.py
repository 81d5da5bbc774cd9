"""Sequence-mode vs windows-mode training on the same synthetic subject: accuracy and wall time.

Both modes take the same number of gradient steps with the same number of
windows per step (sequence mode: ``batch_size`` whole segments, i.e.
``batch_size * n_windows`` windows; windows mode: that many single windows), so
they optimise the same objective and differ only in batch composition. ``batch_size``
is the grid's shared ``train.batch_size``: a ``per_model`` section's training
settings (the demo trains CNN3D in windows mode, 128 windows a step) are replaced by
the two modes compared here.

    .venv/bin/python bench/compare_train_modes.py [--params params/demo.yaml]
        [--model cnn3d] [--augmentation combined]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from robustemg.data.windows import n_windows
from robustemg.experiment import run as experiment
from robustemg.experiment.config import apply_overrides, load_grid, load_run_config

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--params", default=str(REPO / "params" / "demo.yaml"))
    parser.add_argument("--model", default="cnn3d")
    parser.add_argument("--augmentation", default="combined")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    cfg = load_run_config(args.params, model=args.model, augmentation=args.augmentation, subject=1)
    run = experiment.load_run_data(cfg)
    banks = experiment.make_banks(cfg, run.n_grids)
    per_segment = n_windows(run.prepared.train.n_samples, run.window_samples, run.step_samples)
    segments = load_grid(args.params).settings["train"]["batch_size"]  # shared, not per_model
    modes = {
        "sequence": apply_overrides(cfg, {"train.mode": "sequence", "train.batch_size": segments}),
        "windows": apply_overrides(
            cfg, {"train.mode": "windows", "train.batch_size": segments * per_segment}
        ),
    }
    print(
        f"{args.model}, augmentation {args.augmentation}, {cfg['train']['epochs']} epochs x "
        f"{cfg['train']['max_batches_per_epoch']} steps, {segments * per_segment} windows per "
        f"step, torch threads {args.threads}"
    )
    print(
        f"{'mode':>9} {'train s':>8} {'windows/s':>10} {'acc 0%':>7} {'acc 25%':>8} {'acc 50%':>8}"
    )
    for mode, mode_cfg in modes.items():
        model = experiment.make_model(mode_cfg, run)
        t0 = time.perf_counter()
        history = experiment.train_model(mode_cfg, run, model, banks, progress=False)
        seconds = time.perf_counter() - t0
        acc = experiment.evaluate_model(mode_cfg, run, model, banks, progress=False).accuracy_by_rate
        rate = history["n_windows"].sum() / seconds
        print(
            f"{mode:>9} {seconds:8.1f} {rate:10.0f} {acc[0.0]:7.3f} {acc[0.25]:8.3f} {acc[0.5]:8.3f}"
        )


if __name__ == "__main__":
    main()
