"""The quality monitor's cost in the streaming decoder, now and at an older commit, in one run.

Issue 27's cost targets at paper size (2 grids of 8 x 8 at 2048 Hz, 20-sample steps,
102-sample monitor windows, 410-sample decoder windows): the monitor adds <= 0.5 ms to a
step on average, and the decoder's p99 step with the monitor stays below 9.77 ms (the
signal's 20 samples). On a shared machine the figures of two runs cannot be compared, so
this script times the current code and, with ``--baseline REV``, the package as it was at
git revision REV (extracted with ``git archive`` into a temporary folder and imported as
``robustemg_baseline``) on the same chunks, step by step, the variants' order rotating
each step. Both the wall time and the thread's CPU time of each call are recorded: under
load the wall time counts the time the process waited for a core, the CPU time does not.

For each model (seeded untrained CNN3D and CapsNet3D, ``--threads`` torch threads):

* the monitor alone (``StreamingQuality.push``): p50 / p99 / mean per step, and the median
  of the steps where a window ends and of the others;
* ``StreamingDecoder.push`` without a monitor and with it (current, and baseline: the current
  decoder with the baseline's ``StreamingQuality`` as its ``quality``): p50 / p99 / mean, and
  the mean the monitor adds.

The baseline's masks are checked equal to the current code's at every step.

    .venv/bin/python bench/stream_monitor_cost.py --steps 200 --baseline ab1c7aa
    .venv/bin/python bench/stream_monitor_cost.py --steps 100 --models cnn3d --threads 2
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line  # noqa: E402
from robustemg.faults.quality import QualityMonitor  # noqa: E402
from robustemg.models import build_model  # noqa: E402
from robustemg.realtime import StreamingDecoder, StreamingQuality  # noqa: E402
from stream_faults import FS, emg_like  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
STEP, WINDOW = 20, 410


def baseline_package(rev: str, folder: Path):
    """The ``robustemg`` package at ``rev``, imported as ``robustemg_baseline`` from ``folder``."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "src/robustemg"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    (folder / "src" / "robustemg").rename(folder / "robustemg_baseline")
    sys.path.insert(0, str(folder))
    return importlib.import_module("robustemg_baseline")


def timed(call, *args):
    """(result, wall seconds, CPU seconds of this thread)."""
    w0, c0 = time.perf_counter(), time.thread_time()
    out = call(*args)
    return out, time.perf_counter() - w0, time.thread_time() - c0


def summary(wall: np.ndarray, cpu: np.ndarray) -> str:
    w50, w99 = np.percentile(wall, [50, 99])
    c50, c99 = np.percentile(cpu, [50, 99])
    return (f"wall p50 {w50:6.2f}  p99 {w99:6.2f}  mean {wall.mean():6.2f} | "
            f"CPU p50 {c50:6.2f}  p99 {c99:6.2f}  mean {cpu.mean():6.2f} ms")


def monitor_alone(variants: dict, signal: np.ndarray, steps: int) -> None:
    """StreamingQuality.push of each variant on the same chunks, interleaved."""
    streams = {name: sq_cls(monitor) for name, (monitor, sq_cls) in variants.items()}
    names = list(streams)
    times = {name: ([], [], []) for name in names}  # wall, CPU, a window ended
    n_chunks = signal.shape[1] // STEP
    for i in range(n_chunks):
        chunk = signal[:, i * STEP : (i + 1) * STEP]
        masks = {}
        for name in names[i % len(names):] + names[: i % len(names)]:
            before = streams[name].n_windows
            masks[name], wall, cpu = timed(streams[name].push, chunk)
            times[name][0].append(wall)
            times[name][1].append(cpu)
            times[name][2].append(streams[name].n_windows > before)
        first = masks[names[0]]
        assert all(np.array_equal(m, first) for m in masks.values()), f"the variants' masks differ at chunk {i}"
    print(f"  the monitor alone (StreamingQuality.push), the last {steps} of {n_chunks} steps "
          f"(a window ends every {102 / STEP:.1f}); masks equal at every step")
    for name in names:
        wall, cpu, ended = (np.asarray(t[-steps:]) for t in times[name])
        wall, cpu = 1e3 * wall, 1e3 * cpu
        print(f"    {name:9s} {summary(wall, cpu)}; window steps CPU median {np.median(cpu[ended]):5.2f}, "
              f"other steps {np.median(cpu[~ended]):5.2f} ms")


def decoders(model_name: str, variants: dict, signal: np.ndarray, steps: int) -> None:
    """StreamingDecoder.push without a monitor and with each variant's, interleaved."""
    model = build_model(model_name, seed=0).eval()
    common = dict(fs=FS, mean=np.zeros((2, 8, 8)), std=np.full((2, 8, 8), 0.05), window_samples=WINDOW,
                  step_samples=STEP)
    decs = {"without": StreamingDecoder(model, **common)}
    current = variants["current"][0]
    for name, (monitor, sq_cls) in variants.items():
        # The current decoder, its monitor the variant's StreamingQuality (the decoder reads only
        # the MaskSource protocol of it: push, bad, events).
        dec = StreamingDecoder(model, **common, quality=current)
        dec.quality = sq_cls(monitor)
        decs[f"with {name}"] = dec
    names = list(decs)
    times = {name: ([], []) for name in names}
    n_chunks = signal.shape[1] // STEP
    for i in range(n_chunks):
        chunk = signal[:, i * STEP : (i + 1) * STEP]
        for name in names[i % len(names):] + names[: i % len(names)]:
            scores, wall, cpu = timed(decs[name].push, chunk)
            if scores is not None:
                times[name][0].append(wall)
                times[name][1].append(cpu)
    print(f"  {model_name}: StreamingDecoder.push, the last {steps} steps after the first window")
    means = {}
    for name in names:
        wall, cpu = (1e3 * np.asarray(t[-steps:]) for t in times[name])
        means[name] = (wall.mean(), cpu.mean())
        p99 = np.percentile(wall, 99)
        print(f"    {name:18s} {summary(wall, cpu)}  (wall p99 < 9.77 ms: {'yes' if p99 < 9.77 else 'NO'})")
    for name in names[1:]:
        added = [means[name][k] - means["without"][k] for k in (0, 1)]
        print(f"    monitor {name[5:]:9s} adds {added[0]:5.2f} ms a step (wall mean), {added[1]:5.2f} (CPU mean); "
              f"target <= 0.5 ms")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=200, help="steps timed (after the first window)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--models", default="cnn3d,capsnet3d")
    p.add_argument("--baseline", metavar="REV", help="also time the package at this git revision")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(machine_line(args.threads))
    train = emg_like(2, 2.0, args.seed)
    signal = emg_like(1, (WINDOW + STEP * (args.steps + 1)) / FS + 0.01, args.seed + 7)[0]
    variants = {"current": (QualityMonitor(FS).fit(train), StreamingQuality)}
    with tempfile.TemporaryDirectory() as folder:
        if args.baseline:
            old = baseline_package(args.baseline, Path(folder))
            old_quality = importlib.import_module(old.__name__ + ".faults.quality")
            old_realtime = importlib.import_module(old.__name__ + ".realtime")
            variants[args.baseline] = (old_quality.QualityMonitor(FS).fit(train), old_realtime.StreamingQuality)
        monitor_alone(variants, signal, args.steps)
        for name in args.models.split(","):
            decoders(name, variants, signal, args.steps)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.1f} at the end")


if __name__ == "__main__":
    main()
