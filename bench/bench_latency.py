"""Benchmark 4: latency of one window through each model, and of the streaming decoder's steps.

At paper size (2048 Hz, 410-sample windows, 20-sample steps = 10 ms, 65 gestures,
seeded untrained models: the cost depends on shapes only):

- ``forward`` of one window ``(1, 2, 410, 6, 6)``, the cost a decoder without caching
  pays every step, with the fast paths (``models.fastconv``, FCCaps' no-grad routing)
  and without them (every layer's own ``F.conv3d``, the autograd routing);
- :class:`robustemg.realtime.StreamingDecoder` fed ``--steps`` raw chunks
  ``(2, 20, 8, 8)`` after its first window: per-step wall time of ``push``
  (preprocessing, the new positions of every layer, the head), as percentiles; for
  CNN3D both formulations of its 100-tap layers (FFT, the default, and GEMM).

Everything is measured with one torch thread and then with two (both cores of the
2-core CPU the targets name), side by side in one run.

Targets: at most 2 ms per step for CNN3D and 5 ms for CapsNet3D; a step
must also fit its 10 ms of signal to keep up in real time.

    .venv/bin/python bench/bench_latency.py
    .venv/bin/python bench/bench_latency.py --steps 500 --threads 2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line, repeat_times  # noqa: E402
from robustemg.data.windows import window_params  # noqa: E402
from robustemg.models import build_model, fast_paths  # noqa: E402
from robustemg.realtime import StreamingDecoder  # noqa: E402

TARGET_MS = {"cnn3d": 2.0, "capsnet3d": 5.0}


def percentiles(times_s: list[float]) -> str:
    ms = 1e3 * np.asarray(times_s)
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return f"p50 {p50:6.2f}  p90 {p90:6.2f}  p99 {p99:6.2f}  max {ms.max():6.2f} ms"


def stream_times(model, fs, window_samples, step_samples, n_steps, seed, **kwargs):
    """Per-push wall times after the first window, and the first window's push."""
    rng = np.random.default_rng(seed)
    decoder = StreamingDecoder(
        model,
        fs=fs,
        mean=np.zeros((2, 8, 8)),
        std=np.ones((2, 8, 8)),
        window_samples=window_samples,
        step_samples=step_samples,
        **kwargs,
    )
    warm = -(-window_samples // step_samples)
    chunks = rng.standard_normal((warm + n_steps, 2, step_samples, 8, 8)) * 0.05
    times, first = [], None
    for chunk in chunks:
        start = time.perf_counter()
        out = decoder.push(chunk)
        elapsed = time.perf_counter() - start
        if out is None:
            continue
        if first is None:
            first = elapsed
        else:
            times.append(elapsed)
    return times, first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["cnn3d", "capsnet3d"])
    parser.add_argument("--steps", type=int, default=300, help="timed decoder steps")
    parser.add_argument("--repeats", type=int, default=20, help="timed window forwards")
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts, in turn"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    fs = 2048.0
    window_samples, step_samples = window_params(fs)
    print(
        f"paper size: {fs:g} Hz, window {window_samples} samples, step {step_samples} samples "
        f"= {step_samples / fs * 1e3:.2f} ms of signal per step"
    )
    for threads in args.threads:
        torch.set_num_threads(threads)
        print(machine_line(threads))
        measure(args, fs, window_samples, step_samples)


def measure(args, fs: float, window_samples: int, step_samples: int) -> None:
    """Window forwards and decoder steps of each model at the current torch thread count."""
    x = torch.rand(1, 2, window_samples, 6, 6, generator=torch.Generator().manual_seed(args.seed))
    for name in args.models:
        model = build_model(name, n_grids=2, n_times=window_samples, n_outputs=65, seed=args.seed)
        model.eval()
        with torch.inference_mode():
            forward = repeat_times(lambda m=model: m(x), args.repeats, warmup=2)
            with fast_paths(enabled=False):
                native = repeat_times(lambda m=model: m(x), max(3, args.repeats // 4), warmup=1)
        print(f"{name:10s} forward, one window     {percentiles(forward)}")
        print(f"{name:10s}   (fast paths off)      {percentiles(native)}")
        variants = {"": {}}
        if name == "cnn3d":
            variants = {" (FFT)": {}, " (GEMM)": {"use_fft": False}}
        for label, kwargs in variants.items():
            times, first = stream_times(
                model, fs, window_samples, step_samples, args.steps, args.seed, **kwargs
            )
            p50 = float(np.median(times)) * 1e3
            verdict = "meets" if p50 <= TARGET_MS[name] else "misses"
            print(
                f"{name:10s} stream step{label:7s}   {percentiles(times)}  over {len(times)} "
                f"steps; first window {first * 1e3:.1f} ms; p50 {verdict} the "
                f"{TARGET_MS[name]:g} ms target; "
                f"{np.mean(np.asarray(times) * 1e3 <= step_samples / fs * 1e3):.1%} of steps "
                "within 10 ms"
            )
            print(
                f"{'':10s}   speed-up per step vs a full window forward: "
                f"{np.median(forward) / np.median(times):.1f}x"
            )


if __name__ == "__main__":
    main()
