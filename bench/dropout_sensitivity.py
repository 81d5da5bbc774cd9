"""What makes electrode dropout hurt: one factor changed at a time from the demo's settings.

Trains the 0%-augmentation CNN3D of ``params/demo.yaml`` once per factor and
prints its accuracy without dropout and its relative drop at 10% and 25% test
dropout (30 masks per rate, centre shift patch), the paper's measure
(CNN3D: 0.794 -> 0.423 at 10%, a 47% drop). Factors, each alone:

* ``baseline``: the demo's subject (differential, calibrated field, 8 gestures)
  and model (width 0.25 with batch norm);
* ``monopolar``: the file holds the contacts instead of their differences;
* ``smooth field``: the earlier, more redundant volume conductor
  (``volume_conductor: smooth, noise_rms: 0.004``, simulator version 2's field);
* ``24 gestures``, ``65 gestures``: more classes (65 is the paper's);
* ``wider, no batch norm``: width 0.5 without batch norm (the paper's CNN has
  none; the full width 1.0 is beyond a CPU bench);
* ``2x steps``: twice the training steps.

Every run uses the same seeds (subject, training, masks). To fit a loaded
2-core CPU, every training is shortened from the demo's 250 steps to
``--epochs`` x ``--batches`` (default 4 x 25 = 100 steps of 128 windows) and
the windows step is 0.1 s instead of 39 ms (fewer test windows per mask);
the synthetic subjects are cached under ``--folder`` (one folder per
subject setting). Per-run CPU time is ``time.process_time`` with one torch
thread.

Usage::

    PYTHONPATH=src .venv/bin/python bench/dropout_sensitivity.py [--factors baseline monopolar ...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from robustemg.core.paths import repo_root
from robustemg.experiment.config import load_run_config
from robustemg.experiment.run import run_experiment

#: factor -> (subject-file folder name, overrides of the demo's run config)
FACTORS: dict[str, tuple[str, dict]] = {
    "baseline": ("baseline", {}),
    "monopolar": ("monopolar", {"data.synthetic.recording": "monopolar"}),
    "smooth field": (
        "smooth",
        {"data.synthetic.volume_conductor": "smooth", "data.synthetic.noise_rms": 0.004},
    ),
    "wider, no batch norm": (
        "baseline",
        {"model_options.cnn3d.width": 0.5, "model_options.cnn3d.batch_norm": False},
    ),
    "24 gestures": ("g24", {"data.synthetic.n_gestures": 24}),
    "2x steps": ("baseline", {"__steps_factor__": 2}),
    "65 gestures": ("g65", {"data.synthetic.n_gestures": 65}),
}


def run_factor(name: str, args: argparse.Namespace) -> dict[str, float]:
    folder, changes = FACTORS[name]
    changes = dict(changes)
    epochs = args.epochs * changes.pop("__steps_factor__", 1)
    overrides = {
        "data.folder": str(Path(args.folder) / folder),
        "train.epochs": epochs,
        "train.max_batches_per_epoch": args.batches,
        "train.num_threads": 1,
        "windows.step_s": args.step_s,
        "augment.n_test_masks": args.masks,
        "evaluate.rates": [0.0, 0.1, 0.25],
        **changes,
    }
    cfg = load_run_config(
        repo_root() / "params" / "demo.yaml",
        model="cnn3d",
        augmentation="0",
        subject=1,
        overrides=overrides,
    )
    t0 = time.process_time()
    result = run_experiment(cfg, progress=False)
    acc = result.accuracy_by_rate
    return {
        "acc0": acc[0.0],
        "acc10": acc[0.1],
        "acc25": acc[0.25],
        "drop10": 1 - acc[0.1] / acc[0.0],
        "drop25": 1 - acc[0.25] / acc[0.0],
        "steps": epochs * args.batches,
        "cpu_s": time.process_time() - t0,
        **{f"{k}_s": v for k, v in result.seconds.items() if k in ("train", "test")},
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--factors", nargs="+", choices=list(FACTORS), default=list(FACTORS))
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--batches", type=int, default=25, help="batches per epoch")
    parser.add_argument("--step-s", type=float, default=0.1, help="window step, seconds")
    parser.add_argument("--masks", type=int, default=30, help="test masks per rate")
    parser.add_argument(
        "--folder", default=str(repo_root() / "data" / "ablation"), help="subject-file cache"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    head = (
        f"{'factor':22}  {'steps':>5}  {'acc 0%':>6}  {'acc 10%':>7}  {'acc 25%':>7}  "
        f"{'drop 10%':>8}  {'drop 25%':>8}  {'CPU s':>6}"
    )
    rows = []
    for name in args.factors:
        r = run_factor(name, args)
        rows.append(
            f"{name:22}  {r['steps']:5d}  {100 * r['acc0']:6.1f}  {100 * r['acc10']:7.1f}  "
            f"{100 * r['acc25']:7.1f}  {100 * r['drop10']:7.0f}%  {100 * r['drop25']:7.0f}%  "
            f"{r['cpu_s']:6.0f}"
        )
        print(f"done: {rows[-1]}", flush=True)
    print(
        "\nCNN3D, 0% augmentation, demo settings but one factor changed; relative drop = "
        "1 - acc(rate) / acc(0%) (paper CNN3D: 47% at 10%)"
    )
    print(head)
    print("\n".join(rows))


if __name__ == "__main__":
    main()
