"""Benchmark 2: training throughput in sequence vs windows mode, and the data pipeline's overhead.

For each model, the real :class:`robustemg.training.trainer.Trainer` runs one capped epoch
(``--batches`` batches after a warm-up batch) on the "combined" augmentation (25
mask copies x 9 shift patches) of prepared training segments, in both modes:

- ``sequence``: batches of ``--seq-batch`` whole segments through ``forward_windows``
  (every window of a segment from one trunk pass);
- ``windows``: batches of ``--win-batch`` single windows through ``forward``.

Throughput is windows (training examples) per second. The pipeline overhead is the
epoch time through the lazy datasets and ``BatchLoader`` minus the same Trainer
epoch over the same batches built beforehand (ready tensors), relative to the
latter. Target: at most 10%.

Presets: ``paper`` (2048 Hz, 2458-sample segments, 410/20 windows, 65 gestures,
full-width models; CPU steps take seconds) and ``demo`` (params/demo.yaml: 1024 Hz,
1229 samples, 205/10, 12 gestures, width 0.25 / 0.125, time_scale 0.5). The
training segments are random rectified arrays of the prepared shape (timings depend
on shapes only), 195 segments for the paper preset (65 gestures x 3 repetitions).

    .venv/bin/python bench/bench_training.py
    .venv/bin/python bench/bench_training.py --preset demo --batches 10
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line, random_prepared  # noqa: E402
from robustemg.augmentation.masks import make_mask_banks, training_masks  # noqa: E402
from robustemg.data.windows import window_params  # noqa: E402
from robustemg.models import build_model  # noqa: E402
from robustemg.training.datasets import BatchLoader, SegmentDataset, WindowDataset  # noqa: E402
from robustemg.training.trainer import TrainConfig, Trainer  # noqa: E402

PRESETS = {
    "paper": dict(
        fs=2048.0, n_outputs=65, n_segments=195, width={}, time_scale=1.0, seq=2, win=16
    ),
    "demo": dict(
        fs=1024.0,
        n_outputs=12,
        n_segments=36,
        width={"cnn3d": 0.25, "capsnet3d": 0.125},
        time_scale=0.5,
        seq=8,
        win=256,
    ),
}


class ReadyBatches:
    """A loader over batches built beforehand: the model step alone, no data pipeline."""

    def __init__(self, batches: list[tuple[torch.Tensor, torch.Tensor]]):
        self.batches = batches

    def set_epoch(self, epoch: int) -> None:
        pass

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


def epoch_seconds(model, mode, loader, geometry, seed) -> float:
    """Seconds of one Trainer epoch over ``loader`` (the Trainer's own clock)."""
    config = TrainConfig(mode=mode, epochs=1, batch_size=1, device="cpu", seed=seed)
    trainer = Trainer(model, config, progress=False, **geometry)
    history = trainer.fit(loader, resume=False)
    return float(history["seconds"].iloc[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    parser.add_argument("--models", nargs="+", default=["cnn3d", "capsnet3d"])
    parser.add_argument("--batches", type=int, default=3, help="timed batches per epoch")
    parser.add_argument("--seq-batch", type=int, help="segments per sequence batch (preset's)")
    parser.add_argument("--win-batch", type=int, help="windows per windows batch (preset's)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    preset = PRESETS[args.preset]
    args.seq_batch = args.seq_batch or preset["seq"]
    args.win_batch = args.win_batch or preset["win"]
    print(machine_line(args.threads))

    train = random_prepared(
        args.seed, preset["n_segments"], fs=preset["fs"], n_classes=preset["n_outputs"]
    )
    window_samples, step_samples = window_params(train.fs)
    geometry = dict(window_samples=window_samples, step_samples=step_samples)
    masks = training_masks("combined", make_mask_banks([0.1, 0.25, 0.5, 0.75], seed=args.seed))
    datasets = {
        "sequence": (SegmentDataset(train, masks=masks, **geometry), args.seq_batch),
        "windows": (WindowDataset(train, masks=masks, **geometry), args.win_batch),
    }
    print(
        f"preset {args.preset}: {train.emg.shape} training segments, windows {window_samples}/"
        f"{step_samples}; combined augmentation; {args.batches} timed batches per mode after "
        "one warm-up batch; Trainer epochs (forward, loss, backward, Adam)"
    )
    for name in args.models:
        for mode, (dataset, batch_size) in datasets.items():
            model = build_model(
                name,
                n_grids=2,
                n_times=window_samples,
                n_outputs=preset["n_outputs"],
                time_scale=preset["time_scale"],
                seed=args.seed,
                **({"width": preset["width"][name]} if name in preset["width"] else {}),
            )
            loader = BatchLoader(
                dataset, batch_size, seed=args.seed, max_batches=args.batches + 1
            )
            loader.set_epoch(0)
            batches = list(loader)
            per_batch = int(batches[0][1].numel())  # windows per batch (labels)
            # Warm-up: one batch, untimed (allocator, oneDNN primitives, FFT plans).
            epoch_seconds(model, mode, ReadyBatches(batches[:1]), geometry, args.seed)
            ready = ReadyBatches(batches[1:])
            timed_loader = BatchLoader(
                dataset, batch_size, seed=args.seed + 1, max_batches=args.batches
            )
            pipeline_s = epoch_seconds(model, mode, timed_loader, geometry, args.seed)
            ready_s = epoch_seconds(model, mode, ready, geometry, args.seed)
            n_win = per_batch * args.batches
            overhead = (pipeline_s - ready_s) / ready_s
            build_s = np.median(
                [_time_batch(dataset, batch_size, args.seed + 2 + i) for i in range(3)]
            )
            print(
                f"{name:10s} {mode:8s} batch {batch_size:3d} ({per_batch:4d} windows): "
                f"{n_win / pipeline_s:8.1f} windows/s with the data pipeline, "
                f"{n_win / ready_s:8.1f} on ready tensors; pipeline overhead {overhead:+6.1%} "
                f"(one get_batch {build_s * 1e3:.1f} ms = {build_s / (ready_s / args.batches):.2%} "
                "of a step)"
            )


def _time_batch(dataset, batch_size: int, seed: int) -> float:
    """Seconds of one ``get_batch`` of random items."""
    import time

    picks = np.random.default_rng(seed).choice(len(dataset), batch_size, replace=False)
    start = time.perf_counter()
    dataset.get_batch(picks)
    return time.perf_counter() - start


if __name__ == "__main__":
    main()
