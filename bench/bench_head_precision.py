"""Benchmark: the streaming decoder's reduced-precision heads (``head_dtype``) beside float32.

At paper size (2048 Hz, 410-sample windows, 20-sample steps, 65 outputs, seeded
untrained models: the cost depends on shapes only) one :class:`StreamingDecoder` per
setting (float32, bfloat16, float16, int8) is fed the demo subject's test stream,
the decoders in lockstep: each chunk is pushed to every decoder in turn, so load on
the machine falls on all settings alike. The demo subject is the synthetic subject
of ``params/demo.yaml`` (8 gestures, 3 s movements, 2 s rests) recorded at the paper's
2048 Hz instead of 1024 Hz so that the paper-size models read it; its test stream is
repetitions 2 and 5, each segment (with 0.25 s of context) a separate stream
(the decoders reset before it, as :func:`robustemg.realtime.replay` does).

Printed per model and setting: the head's weight bytes, the per-step wall time of
``push`` (p50, p99) and its p50 as a fraction of float32's, and the share of steps
whose decision (the argmax of the scores) equals the float32 decoder's, with the
largest score difference relative to float32's largest score.

Targets: decisions agree on >= 99.5% of steps; CapsNet3D's step p50 at most 0.6
times float32's with a reduced head; CNN3D's unchanged or faster.

    .venv/bin/python bench/bench_head_precision.py
    .venv/bin/python bench/bench_head_precision.py --segments 4 --threads 2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import BENCH_DATA, machine_line  # noqa: E402
from robustemg.data import load_subject  # noqa: E402
from robustemg.data.windows import window_params  # noqa: E402
from robustemg.models import build_model  # noqa: E402
from robustemg.realtime import StreamingDecoder  # noqa: E402
from robustemg.realtime.head import HEAD_DTYPES  # noqa: E402
from robustemg.simulation.synthetic import ensure_subject_file  # noqa: E402

FS = 2048.0
#: params/demo.yaml's synthetic subject, at the paper's sampling rate.
DEMO_SYNTHETIC = {"n_gestures": 8, "movement_s": 3.0, "rest_s": 2.0, "fs": FS}
TEST_REPETITIONS = (2, 5)


def demo_test_stream(n_segments: int | None):
    """The demo subject's test segments (raw, 0.25 s context), the first ``n_segments`` (None: all)."""
    path = ensure_subject_file(BENCH_DATA / "demo2048", 1, **DEMO_SYNTHETIC)
    segments = load_subject(path, context_s=0.25).select_repetitions(list(TEST_REPETITIONS))
    if n_segments is not None and n_segments < segments.n_segments:
        # Spread over the gestures: every k-th segment.
        pick = np.linspace(0, segments.n_segments - 1, n_segments).round().astype(int)
        segments = segments.select(pick)
    return segments


def lockstep(decoders: dict[str, StreamingDecoder], segments) -> tuple[dict, dict]:
    """Per-step push times (s) and scores of every decoder, fed the same chunks in turn."""
    times = {k: [] for k in decoders}
    scores = {k: [] for k in decoders}
    step = next(iter(decoders.values())).step_samples
    for index in range(segments.n_segments):
        for dec in decoders.values():
            dec.reset()
        emg = segments.emg[index]
        for start in range(0, emg.shape[1] - step + 1, step):
            chunk = emg[:, start : start + step]
            for name, dec in decoders.items():
                t0 = time.perf_counter()
                out = dec.push(chunk)
                elapsed = time.perf_counter() - t0
                if out is not None:
                    times[name].append(elapsed)
                    scores[name].append(out)
    return times, scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["cnn3d", "capsnet3d"])
    parser.add_argument(
        "--segments", type=int, default=6, help="test segments streamed (of 16; 0 = all)"
    )
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    window_samples, step_samples = window_params(FS)
    segments = demo_test_stream(args.segments or None)
    prepared_mean = np.zeros((2, 8, 8))
    # z-score statistics of the stream itself (the decoders only need a scale)
    std = segments.emg.std(axis=(0, 2)).astype(np.float64)
    print(
        f"paper size: {FS:g} Hz, window {window_samples}, step {step_samples} samples; demo "
        f"subject's test stream: {segments.n_segments} segments of {segments.n_samples} samples"
    )
    print(machine_line(args.threads))
    for name in args.models:
        model = build_model(name, n_grids=2, n_times=window_samples, n_outputs=65, seed=args.seed)
        model.eval()
        decoders = {
            dtype: StreamingDecoder(
                model,
                fs=FS,
                mean=prepared_mean,
                std=std,
                window_samples=window_samples,
                step_samples=step_samples,
                head_dtype=dtype,
            )
            for dtype in HEAD_DTYPES
        }
        times, scores = lockstep(decoders, segments)
        ref_ms = 1e3 * np.asarray(times["float32"])
        ref = np.asarray(scores["float32"])
        base = decoders["float32"].head_weight_bytes
        for dtype, dec in decoders.items():
            ms = 1e3 * np.asarray(times[dtype])
            got = np.asarray(scores[dtype])
            p50, p99 = np.percentile(ms, [50, 99])
            agree = np.mean(got.argmax(axis=1) == ref.argmax(axis=1))
            diff = np.abs(got - ref).max() / np.abs(ref).max()
            print(
                f"{name:10s} head {dtype:8s} {dec.head_weight_bytes / 1e6:6.2f} MB "
                f"({dec.head_weight_bytes / base:4.2f}x)  step p50 {p50:6.2f} p99 {p99:6.2f} ms "
                f"({p50 / np.median(ref_ms):4.2f}x float32's p50)  decisions agree "
                f"{agree:7.2%} of {len(ms)} steps, max |score diff| {diff:.1e} of max score"
            )


if __name__ == "__main__":
    main()
