"""Benchmark 3: peak memory of load + prepare + combined augmented dataset, full-size subject.

The full-size synthetic subject (65 gestures x 5 repetitions at 2048 Hz, written once
to ``data/bench/s1.mat``) goes through the pipeline a run uses: ``load_subject``
(1.2 s segments with ``--context-s`` of filter context on each side),
``prepare_subject`` (band-pass, z-score, rectify; train repetitions 1, 3, 4 and test
2, 5), then the "combined" training datasets (25 mask copies x 9 shift patches as
index tables: ``WindowDataset`` and ``SegmentDataset``) and the test dataset of one
rate's 30 masks. The loaded segments are dropped once prepared, as
``experiment.py`` does.

Prints the process's peak resident set (Linux ``VmHWM``) above its resident set
before loading, for each stage and overall, against the size of the prepared arrays
(train + test ``emg``). Target (issue 8): the overall peak at most 2x the prepared
arrays.

    .venv/bin/python bench/bench_memory.py
    .venv/bin/python bench/bench_memory.py --context-s 0
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import BENCH_DATA  # noqa: E402
from robustemg.augment import make_mask_banks, training_masks  # noqa: E402
from robustemg.data import load_subject  # noqa: E402
from robustemg.data.synthetic import ensure_subject_file  # noqa: E402
from robustemg.datasets import SegmentDataset, WindowDataset  # noqa: E402
from robustemg.preprocess import prepare_subject  # noqa: E402
from robustemg.windows import window_params  # noqa: E402

MB = 2**20

try:
    _LIBC = ctypes.CDLL("libc.so.6")
except OSError:  # not glibc
    _LIBC = None


def status_mb(field: str) -> float:
    """A /proc/self/status memory field (VmRSS, VmHWM) in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"/proc/self/status has no {field} (not Linux?)")


def reset_peak() -> float:
    """Collect garbage, return freed heap to the OS, reset VmHWM; the RSS now (MB)."""
    gc.collect()
    if _LIBC is not None:
        _LIBC.malloc_trim(0)
    Path("/proc/self/clear_refs").write_text("5")
    return status_mb("VmRSS")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--context-s", type=float, default=0.25)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    path = ensure_subject_file(BENCH_DATA, 1)
    base = reset_peak()
    print(f"subject file {path} ({path.stat().st_size / MB:,.0f} MB); RSS before loading {base:.0f} MB")

    segments = load_subject(path, context_s=args.context_s)
    load_peak = status_mb("VmHWM") - base
    loaded_mb = segments.emg.nbytes / MB
    prepared = prepare_subject(segments)
    prepare_peak = status_mb("VmHWM") - base
    del segments  # experiment.py keeps only the prepared subject
    prepared_mb = (prepared.train.emg.nbytes + prepared.test.emg.nbytes) / MB
    after_prepare = reset_peak()

    window_samples, step_samples = window_params(prepared.train.fs)
    geometry = dict(window_samples=window_samples, step_samples=step_samples)
    banks = make_mask_banks((0.0, 0.1, 0.25, 0.5, 0.75), seed=args.seed)
    masks = training_masks("combined", banks)
    windows = WindowDataset(prepared.train, masks=masks, **geometry)
    sequences = SegmentDataset(prepared.train, masks=masks, **geometry)
    tests = WindowDataset(prepared.test, masks=banks.test[0.5], **geometry)
    datasets_peak = status_mb("VmHWM") - base
    overall = max(load_peak, prepare_peak, datasets_peak)

    print(
        f"loaded segments {loaded_mb:,.0f} MB (with {args.context_s:g} s context each side); "
        f"prepared arrays (train {prepared.train.emg.shape} + test {prepared.test.emg.shape}) "
        f"{prepared_mb:,.0f} MB"
    )
    print(f"  load_subject                     peak +{load_peak:7.0f} MB")
    print(f"  + prepare_subject                peak +{prepare_peak:7.0f} MB")
    print(
        f"  + combined datasets              peak +{datasets_peak:7.0f} MB "
        f"({len(windows):,} window items, {len(sequences):,} segment items, {len(tests):,} test "
        f"items; they add {status_mb('VmHWM') - after_prepare:.0f} MB)"
    )
    verdict = "meets" if overall <= 2 * prepared_mb else "misses"
    print(
        f"overall peak +{overall:,.0f} MB = {overall / prepared_mb:.2f}x the prepared arrays "
        f"({verdict} the 2x target)"
    )


if __name__ == "__main__":
    main()
