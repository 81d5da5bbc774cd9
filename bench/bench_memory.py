"""Benchmark 3: peak memory of load + prepare + combined augmented dataset, full-size subject.

The full-size synthetic subject (65 gestures x 5 repetitions at 2048 Hz, written once
to ``data/bench/s1.mat``) goes through both ways of loading and preparing it, side by
side in one process (1.2 s segments with ``--context-s`` of filter context on each side;
band-pass, z-score, rectify; train repetitions 1, 3, 4 and test 2, 5):

- two-step: ``load_subject`` then ``prepare_subject``, the loaded segments dropped once
  prepared (the reference, ``tests.reference.prepare_subject``);
- fused: ``load_prepared_subject``, a chunk of segments at a time into the prepared
  arrays, what ``experiment.load_run_data`` runs.

Both results are checked identical (a digest of every array). Then the "combined"
training datasets (25 mask copies x 9 shift patches as index tables: ``WindowDataset``
and ``SegmentDataset``) and the test dataset of one rate's 30 masks are built on the
fused result.

Prints the process's peak resident set (Linux ``VmHWM``) above its resident set before
each path, and the wall time of each path (the best of ``--repeats``, the paths
alternating so neither gets the warmer page cache), against the size of the prepared
arrays (train + test ``emg``). Target: the overall peak at most 2x the
prepared arrays.

    .venv/bin/python bench/bench_memory.py
    .venv/bin/python bench/bench_memory.py --context-s 0 --chunk-segments 64
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import hashlib
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import BENCH_DATA  # noqa: E402
from robustemg.augmentation.masks import make_mask_banks, training_masks  # noqa: E402
from robustemg.data import load_subject  # noqa: E402
from robustemg.data.windows import window_params  # noqa: E402
from robustemg.preprocessing.prepare import (  # noqa: E402
    DEFAULT_CHUNK_SEGMENTS,
    PreparedSubject,
    load_prepared_subject,
)
from robustemg.simulation.synthetic import ensure_subject_file  # noqa: E402
from robustemg.training.datasets import SegmentDataset, WindowDataset  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test oracles
from reference import prepare_subject  # noqa: E402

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


def digest(prepared: PreparedSubject) -> str:
    """A digest of every array of a prepared subject (to compare two without holding both)."""
    h = hashlib.blake2b()
    for split in (prepared.train, prepared.test):
        for arr in (split.emg, split.gesture, split.repetition):
            h.update(str((arr.dtype, arr.shape)).encode())
            h.update(arr.data)
        h.update(repr((split.fs, split.subject, split.context_samples, split.skipped)).encode())
    for arr in (prepared.mean, prepared.std):
        h.update(arr.tobytes())
    return h.hexdigest()


def two_step(path: Path, context_s: float) -> tuple[PreparedSubject, dict[str, float]]:
    """``prepare_subject(load_subject(...))``: peaks above the RSS before it (MB), seconds."""
    base = reset_peak()
    start = time.perf_counter()
    segments = load_subject(path, context_s=context_s)
    load_peak = status_mb("VmHWM") - base
    loaded_mb = segments.emg.nbytes / MB
    prepared = prepare_subject(segments)
    seconds = time.perf_counter() - start
    del segments  # experiment.py kept only the prepared subject
    peak = status_mb("VmHWM") - base
    return prepared, {"load": load_peak, "peak": peak, "seconds": seconds, "loaded_mb": loaded_mb}


def fused(path: Path, context_s: float, chunk: int) -> tuple[PreparedSubject, dict[str, float]]:
    """``load_prepared_subject(...)``: peak above the RSS before it (MB), seconds, that RSS."""
    base = reset_peak()
    start = time.perf_counter()
    prepared = load_prepared_subject(path, context_s=context_s, chunk_segments=chunk)
    seconds = time.perf_counter() - start
    return prepared, {"peak": status_mb("VmHWM") - base, "seconds": seconds, "base": base}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--context-s", type=float, default=0.25)
    parser.add_argument("--chunk-segments", type=int, default=DEFAULT_CHUNK_SEGMENTS)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each path (best time)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    path = ensure_subject_file(BENCH_DATA, 1)
    print(f"subject file {path} ({path.stat().st_size / MB:,.0f} MB); RSS {reset_peak():.0f} MB")

    old_runs, new_runs = [], []
    for _ in range(args.repeats):
        prepared, stats = two_step(path, args.context_s)
        old_digest = digest(prepared)
        old_runs.append(stats)
        del prepared
        prepared, stats = fused(path, args.context_s, args.chunk_segments)
        new_runs.append(stats)
        identical = digest(prepared) == old_digest
        if not identical:
            raise SystemExit(
                "load_prepared_subject differs from prepare_subject(load_subject(...))"
            )
        if len(new_runs) < args.repeats:
            del prepared
    fused_base = new_runs[-1]["base"]
    prepared_mb = (prepared.train.emg.nbytes + prepared.test.emg.nbytes) / MB

    after_prepare = reset_peak()
    window_samples, step_samples = window_params(prepared.train.fs)
    geometry = dict(window_samples=window_samples, step_samples=step_samples)
    banks = make_mask_banks((0.0, 0.1, 0.25, 0.5, 0.75), seed=args.seed)
    masks = training_masks("combined", banks)
    windows = WindowDataset(prepared.train, masks=masks, **geometry)
    sequences = SegmentDataset(prepared.train, masks=masks, **geometry)
    tests = WindowDataset(prepared.test, masks=banks.test[0.5], **geometry)
    datasets_peak = status_mb("VmHWM") - fused_base
    datasets_add = status_mb("VmHWM") - after_prepare

    def worst(runs: list[dict[str, float]], key: str) -> float:
        return max(run[key] for run in runs)

    def best(runs: list[dict[str, float]], key: str) -> float:
        return min(run[key] for run in runs)

    old_peak, new_peak = worst(old_runs, "peak"), worst(new_runs, "peak")
    old_s, new_s = best(old_runs, "seconds"), best(new_runs, "seconds")
    print(
        f"loaded segments {old_runs[0]['loaded_mb']:,.0f} MB (with {args.context_s:g} s context "
        f"each side); prepared arrays (train {prepared.train.emg.shape} + test "
        f"{prepared.test.emg.shape}) {prepared_mb:,.0f} MB; results identical: {identical}"
    )
    print(f"  path (best of {args.repeats} for time)                  peak         time")
    print(
        f"  two-step load_subject + prepare_subject   +{old_peak:7,.0f} MB   {old_s:6.2f} s  "
        f"(load_subject alone +{worst(old_runs, 'load'):,.0f} MB)"
    )
    print(
        f"  fused load_prepared_subject ({args.chunk_segments:3d}/chunk)  +{new_peak:7,.0f} MB   "
        f"{new_s:6.2f} s  ({old_s / new_s:.2f}x the two-step speed)"
    )
    print(
        f"  + combined datasets on the fused result  +{datasets_peak:7,.0f} MB   "
        f"({len(windows):,} window items, {len(sequences):,} segment items, {len(tests):,} test "
        f"items; they add {datasets_add:.0f} MB)"
    )
    for name, stage_peak in (("two-step", old_peak), ("fused", new_peak)):
        overall = max(stage_peak, datasets_peak)
        verdict = "meets" if overall <= 2 * prepared_mb else "misses"
        print(
            f"overall peak, {name + ':':9} +{overall:7,.0f} MB = {overall / prepared_mb:.2f}x the "
            f"prepared arrays ({verdict} the 2x target)"
        )


if __name__ == "__main__":
    main()
