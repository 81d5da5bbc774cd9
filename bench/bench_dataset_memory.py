"""Peak RSS that the combined augmented dataset of a full-size subject adds to its prepared arrays.

Target: building the combined dataset (25 mask copies x 9 shift patches x
103 windows x 195 training segments = 4.5 M items; materialised, about 530 GB) adds
less than 50 MB to the prepared arrays.

Stages, each measured as the rise of the process's peak resident set (Linux
``VmHWM``, reset between stages through ``/proc/self/clear_refs``) above the
resident set at its start:

1. mask banks + combined training masks + the window, segment and test datasets;
2. one epoch's shuffled item order (``BatchLoader.indices``), full and capped;
3. one batch of 256 windows (the batch itself is 256 x 2 x 410 x 6 x 6 float32 = 30 MB);
4. iterating 20 batches of 256.

The prepared arrays come from the synthetic subject and ``_reference.prepare_subject`` when
those exist (``--source synthetic``), otherwise (``--source random``, the default
when they are missing) from random float32 arrays of the prepared size: 195 train
and 130 test segments x 2 grids x 2458 samples x 8 x 8.

    .venv/bin/python bench/bench_dataset_memory.py
    .venv/bin/python bench/bench_dataset_memory.py --source random
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import importlib.util
import sys
import tempfile
from pathlib import Path

import numpy as np

from robustemg.augmentation.masks import TEST_RATES, make_mask_banks, training_masks
from robustemg.data import Segments
from robustemg.data.windows import seconds_to_samples, window_params
from robustemg.training.datasets import BatchLoader, SegmentDataset, WindowDataset

MB = 2**20

try:
    _LIBC = ctypes.CDLL("libc.so.6")
except OSError:  # not glibc: no trimming, figures may read low after big frees
    _LIBC = None


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field} (not Linux?)")


class Stage:
    """Context manager: peak RSS rise (MB) during the block, above the RSS at its start."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __enter__(self) -> Stage:
        gc.collect()
        # Hand freed heap pages back to the OS, so that a stage cannot hide its
        # allocations in memory an earlier stage (e.g. preprocessing) freed.
        if _LIBC is not None:
            _LIBC.malloc_trim(0)
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
        self.start_kb = _status_kb("VmRSS")
        return self

    def __exit__(self, *exc) -> None:
        self.peak_mb = (_status_kb("VmHWM") - self.start_kb) / 1024
        print(f"  {self.name:<58s} peak +{self.peak_mb:7.1f} MB")


def random_prepared(seed: int, fs: float = 2048.0) -> tuple[Segments, Segments]:
    """Random rectified float32 segments of the full prepared size (train, test)."""
    rng = np.random.default_rng(seed)
    n_samples = seconds_to_samples(1.2, fs)
    parts = []
    for reps, n_seg in (((1, 3, 4), 195), ((2, 5), 130)):
        emg = rng.standard_normal((n_seg, 2, n_samples, 8, 8), dtype=np.float32)
        np.abs(emg, out=emg)
        parts.append(
            Segments(
                emg=emg,
                gesture=np.repeat(np.arange(65), len(reps)),
                repetition=np.tile(np.asarray(reps), 65),
                fs=fs,
                subject="random",
            )
        )
    return parts[0], parts[1]


def synthetic_prepared(seed: int) -> tuple[Segments, Segments]:
    """The full-size synthetic subject, loaded and prepared like a database file."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test oracles
    from reference import prepare_subject
    from robustemg.data import load_subject
    from robustemg.simulation import synthetic

    with tempfile.TemporaryDirectory() as folder:
        path = synthetic.write_subject_file(Path(folder) / "s1.mat", seed)
        segments = load_subject(path, context_s=0.25)
    prepared = prepare_subject(segments)
    return prepared.train, prepared.test


def have_synthetic() -> bool:
    return all(
        importlib.util.find_spec(name) is not None
        for name in ("robustemg.simulation.synthetic", "robustemg.preprocessing.prepare")
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", choices=("auto", "synthetic", "random"), default="auto")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=256)
    args = parser.parse_args()

    source = args.source
    if source == "auto":
        source = "synthetic" if have_synthetic() else "random"
        if source == "random":
            print("robustemg.simulation.synthetic / robustemg.preprocessing.prepare not available: random arrays")
    train, test = (
        synthetic_prepared(args.seed) if source == "synthetic" else random_prepared(args.seed)
    )
    prepared_mb = (train.emg.nbytes + test.emg.nbytes) / MB
    window_samples, step_samples = window_params(train.fs)
    print(
        f"source {source}: train {train.emg.shape}, test {test.emg.shape} float32, "
        f"prepared arrays {prepared_mb:.1f} MB; windows {window_samples}/{step_samples} samples"
    )
    gc.collect()
    print(f"RSS with the prepared arrays: {_status_kb('VmRSS') / 1024:.1f} MB")

    with Stage("1. banks + combined masks + window/segment/test datasets") as build:
        banks = make_mask_banks(TEST_RATES, seed=args.seed)
        masks = training_masks("combined", banks)
        windows = WindowDataset(train, window_samples, step_samples, masks=masks)
        segments = SegmentDataset(
            train, masks=masks, window_samples=window_samples, step_samples=step_samples
        )
        test_windows = WindowDataset(test, window_samples, step_samples, masks=banks.test[0.5])
    item_bytes = 2 * window_samples * 36 * 4
    print(
        f"     window items {len(windows):,} (materialised: {len(windows) * item_bytes / 2**30:,.0f} GiB), "
        f"segment items {len(segments):,}, test items {len(test_windows):,}"
    )

    loader = BatchLoader(windows, args.batch, seed=args.seed)
    with Stage(f"2a. full epoch order ({len(windows):,} items)"):
        order = loader.indices()
    del order
    capped = BatchLoader(windows, args.batch, seed=args.seed, max_batches=200)
    with Stage(f"2b. capped epoch order (200 batches = {200 * args.batch:,} items)"):
        capped_order = capped.indices()
    with Stage(f"3. one batch of {args.batch} windows"):
        x, y = windows.get_batch(capped_order[: args.batch])
    print(f"     batch x {tuple(x.shape)} {x.dtype}: {x.numpy().nbytes / MB:.1f} MB")
    del x, y
    with Stage(f"4. 20 batches of {args.batch} through BatchLoader"):
        small = BatchLoader(windows, args.batch, seed=args.seed, max_batches=20)
        for batch in small:
            del batch
    print(
        f"dataset build adds {build.peak_mb:.1f} MB to {prepared_mb:.1f} MB of prepared arrays "
        f"(target < 50 MB)"
    )


if __name__ == "__main__":
    main()
