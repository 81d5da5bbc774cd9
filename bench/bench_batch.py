"""Time to build a training batch from the lazy datasets vs one model training step.

Building a batch of 256 windows should cost well under the model's step
time. Prints, on full-size prepared arrays (195 training segments x 2 grids x 2458
samples x 8 x 8 float32, random: the batch cost depends on shapes only):

- ``WindowDataset.get_batch`` of 256 random items for the "0" (clean), "combined"
  (25 mask copies) and "online" augmentations, and ``SegmentDataset.get_batch`` of
  32 segments (the trainer's default sequence mode), median of ``--repeats``;
- one training step (forward, loss, backward, Adam step) of each model in
  ``--models`` on the same batches: ``forward`` on 256 windows and
  ``forward_windows`` on 32 segments, median of ``--step-repeats`` after a warm-up.

Model steps run on CPU with ``--threads`` torch threads (paper-size models on CPU
take seconds to minutes per step; ``--width``/``--time-scale`` shrink them).

    .venv/bin/python bench/bench_batch.py
    .venv/bin/python bench/bench_batch.py --models cnn3d capsnet3d --threads 2
    .venv/bin/python bench/bench_batch.py --models        # batch times only
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import repeat_times  # noqa: E402
from robustemg.augmentation.masks import (  # noqa: E402
    TEST_RATES,
    OnlineMasks,
    make_mask_banks,
    training_masks,
)
from robustemg.data import Segments  # noqa: E402
from robustemg.data.windows import seconds_to_samples, window_params  # noqa: E402
from robustemg.training.datasets import SegmentDataset, WindowDataset  # noqa: E402


def median_time(function, repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``repeats`` calls in seconds, after ``warmup`` calls."""
    return statistics.median(repeat_times(function, repeats, warmup))


def prepared_train(seed: int, fs: float = 2048.0, n_segments: int = 195) -> Segments:
    rng = np.random.default_rng(seed)
    emg = rng.standard_normal((n_segments, 2, seconds_to_samples(1.2, fs), 8, 8), dtype=np.float32)
    np.abs(emg, out=emg)
    return Segments(
        emg=emg,
        gesture=np.repeat(np.arange(65), 3)[:n_segments],
        repetition=np.tile(np.array([1, 3, 4]), 65)[:n_segments],
        fs=fs,
        subject="random",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256, help="windows per batch")
    parser.add_argument("--segments", type=int, default=32, help="segments per batch")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--models", nargs="*", default=["cnn3d"])
    parser.add_argument("--width", type=float, default=1.0)
    parser.add_argument("--time-scale", type=float, default=1.0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--step-repeats", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    train = prepared_train(args.seed)
    window_samples, step_samples = window_params(train.fs)
    banks = make_mask_banks(TEST_RATES, seed=args.seed)
    geometry = {"window_samples": window_samples, "step_samples": step_samples}
    datasets = {
        "0": WindowDataset(train, **geometry),
        "combined": WindowDataset(train, **geometry, masks=training_masks("combined", banks)),
        "online": WindowDataset(train, **geometry, online=OnlineMasks(seed=args.seed)),
    }
    sequence = SegmentDataset(train, masks=training_masks("combined", banks), **geometry)
    rng = np.random.default_rng(args.seed)
    print(
        f"prepared train {train.emg.shape} float32; window {window_samples}, step {step_samples}; "
        f"median of {args.repeats}"
    )
    batch_s = {}
    for name, ds in datasets.items():
        picks = [rng.choice(len(ds), args.batch, replace=False) for _ in range(args.repeats + 1)]
        it = iter(picks)
        batch_s[name] = median_time(lambda ds=ds, it=it: ds.get_batch(next(it)), args.repeats)
        print(
            f"  WindowDataset[{name:>8s}] {len(ds):>9,} items: batch of {args.batch} windows "
            f"{batch_s[name] * 1e3:6.1f} ms"
        )
    picks = iter(
        [rng.choice(len(sequence), args.segments, replace=False) for _ in range(args.repeats + 1)]
    )
    seq_s = median_time(lambda: sequence.get_batch(next(picks)), args.repeats)
    print(
        f"  SegmentDataset[combined] {len(sequence):>9,} items: batch of {args.segments} segments "
        f"{seq_s * 1e3:6.1f} ms"
    )

    if not args.models:
        return
    if importlib.util.find_spec("robustemg.models") is None:
        print("robustemg.models not available: batch times only")
        return
    from robustemg.models import build_model

    x_win, y_win = datasets["combined"].get_batch(rng.choice(len(datasets["combined"]), args.batch))
    x_seq, y_seq = sequence.get_batch(rng.choice(len(sequence), args.segments))
    print(
        f"model steps on CPU, {args.threads} thread(s), width {args.width}, "
        f"time_scale {args.time_scale}, median of {args.step_repeats} after a warm-up"
    )
    for name in args.models:
        model = build_model(
            name,
            n_grids=2,
            n_times=window_samples,
            n_outputs=65,
            width=args.width,
            time_scale=args.time_scale,
            seed=args.seed,
        )
        model.train()
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)

        def window_step(model=model, optimizer=optimizer):
            optimizer.zero_grad(set_to_none=True)
            model.loss(model(x_win), y_win).backward()
            optimizer.step()

        def sequence_step(model=model, optimizer=optimizer):
            optimizer.zero_grad(set_to_none=True)
            scores = model.forward_windows(x_seq, window_samples, step_samples)
            model.loss(scores, y_seq).backward()
            optimizer.step()

        win_step_s = median_time(window_step, args.step_repeats)
        seq_step_s = median_time(sequence_step, args.step_repeats)
        print(
            f"  {name}: step on {args.batch} windows {win_step_s:8.3f} s "
            f"(combined batch build = {batch_s['combined'] / win_step_s:.2%} of it); "
            f"step on {args.segments} segments {seq_step_s:8.3f} s "
            f"(batch build = {seq_s / seq_step_s:.2%})"
        )


if __name__ == "__main__":
    main()
