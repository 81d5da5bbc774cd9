"""Cost of training on realistic contact faults: ``faults+combined`` beside ``combined``.

For each network of a grid file (default params/demo.yaml, its synthetic subject
through the real load and prepare path), the run's own loaders and Trainer train
``--epochs`` epochs with ``combined`` and with ``faults+combined``, alternately for
``--rounds`` rounds (the fastest of each kept), with one torch thread; CPU time is ``time.process_time`` (this process, all threads). The fault
augmentation's cost per epoch is its epoch time plus the pool's build (raw
segments loaded again, faulted, filtered; once per run) spread over the run's
``train.epochs``. Memory is the pool's bytes against the prepared arrays.

Targets (issue 28): CPU time per epoch at most 1.5x the combined augmentation's;
the pool plus the prepared arrays within 2x the prepared arrays.

    .venv/bin/python bench/bench_fault_augment.py
    .venv/bin/python bench/bench_fault_augment.py --epochs 1 --models cnn3d --data-folder /tmp/synth
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line  # noqa: E402
from robustemg.experiment import run as R  # noqa: E402
from robustemg.experiment.config import load_run_config  # noqa: E402
from robustemg.training.trainer import TrainConfig, Trainer  # noqa: E402


def epoch_seconds(cfg: dict, run: R.RunData, banks, epochs: int) -> tuple[float, float]:
    """(CPU s to build the loaders, CPU s per training epoch) of one run config."""
    c0 = time.process_time()
    loader, _ = R.build_loaders(cfg, run, banks)
    build = time.process_time() - c0
    model = R.make_model(cfg, run)
    train = {**cfg["train"], "epochs": epochs, "patience": None}
    trainer = Trainer(model, TrainConfig.from_section(train), window_samples=run.window_samples,
                      step_samples=run.step_samples, progress=False)
    c1 = time.process_time()
    trainer.fit(loader, None)
    return build, (time.process_time() - c1) / epochs


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params/demo.yaml")
    parser.add_argument("--models", default="cnn3d,capsnet3d")
    parser.add_argument("--epochs", type=int, default=2, help="epochs timed per augmentation")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds (the fastest is kept)")
    parser.add_argument("--data-folder", default=None, help="data.folder override (the synthetic cache)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(machine_line(1))
    overrides = {"data.folder": args.data_folder} if args.data_folder else {}
    for model in args.models.split(","):
        cfgs = {aug: load_run_config(args.params, model=model, augmentation=aug, subject=1, overrides=overrides)
                for aug in ("combined", "faults+combined")}
        run = R.load_run_data(cfgs["combined"])
        banks = R.make_banks(cfgs["combined"], run.n_grids)
        # Alternate the two for --rounds rounds and keep each one's fastest: on a shared
        # machine the load moves between runs, and the minimum is the least disturbed.
        rounds = [{aug: epoch_seconds(cfg, run, banks, args.epochs) for aug, cfg in cfgs.items()}
                  for _ in range(args.rounds)]
        times = {aug: tuple(min(r[aug][i] for r in rounds) for i in (0, 1)) for aug in cfgs}
        run_epochs = cfgs["combined"]["train"]["epochs"]
        (b_c, e_c), (b_f, e_f) = times["combined"], times["faults+combined"]
        pool_s = b_f - b_c
        per_epoch = e_f + pool_s / run_epochs
        pool = R.fault_pool(cfgs["faults+combined"], run, run.prepared.train)
        prepared = run.prepared.train.emg.nbytes + run.prepared.test.emg.nbytes
        print(f"{model} ({cfgs['combined']['train']['mode']} mode, {run.prepared.train.n_segments} training "
              f"segments, {run_epochs} epochs a run):")
        print(f"  combined         {e_c:6.2f} CPU s/epoch (loaders {b_c:.2f} s)")
        print(f"  faults+combined  {e_f:6.2f} CPU s/epoch + pool {pool_s:.2f} s once "
              f"= {per_epoch:.2f} s/epoch over the run")
        print(f"  cost ratio {per_epoch / e_c:.2f}x (target <= 1.5x)")
        print(f"  memory: pool {pool.nbytes / 1e6:.1f} MB, prepared arrays {prepared / 1e6:.1f} MB "
              f"(train {run.prepared.train.emg.nbytes / 1e6:.1f} MB): "
              f"{(prepared + pool.nbytes) / prepared:.2f}x the prepared arrays (target <= 2x)")


if __name__ == "__main__":
    main()
