"""GPU readiness in one table: exactness, bf16 training throughput, memory, protocol, grid hours.

On a CUDA machine (default ``--device cuda``), at paper size (2048 Hz, 2458-sample
segments, 410-sample windows every 20 samples = 103 per segment, 65 gestures,
full-width seeded models on random prepared data: the cost depends on shapes only),
for both models it measures and prints as one table:

1. ``exact``: ``forward_windows`` against the per-window reference (``forward`` on each
   window) on the device in float32 with TF32 off: the largest score difference
   relative to the largest score, and the share of windows whose prediction agrees;
2. ``train``: training throughput (windows/s, ms/step) of the real Trainer per mode
   (windows, span ``--spans``, sequence) with bf16 autocast, after a warm-up step;
3. ``memory``: the largest batch (``params/paper.yaml``'s mode for the model) that fits,
   doubling from the paper's batch size up to ``--max-batch``, and its peak allocated
   memory;
4. ``protocol``: the dropout protocol's time for one subject, extrapolated from the
   real ``evaluate_dropout`` on a subset (``--protocol-segments`` segments x one 50%
   mask x the centre offset) to 130 segments x 103 windows x 9 offsets x 121 masks;
5. ``grid``: the paper grid's device-hours from (2) and (4) at ``params/paper.yaml``'s
   settings (bench/grid_cost.py's expansion of the grid).

It is sized to finish in under 8 minutes on one H100-class card. ``--tiny`` runs the
same code on the CPU with tiny models and a tiny geometry (seconds; the figures then
describe nothing but the code path, and the tests run it).

    PYTHONPATH=src .venv/bin/python bench/gpu_check.py
    PYTHONPATH=src .venv/bin/python bench/gpu_check.py --tiny
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line, random_prepared  # noqa: E402
from grid_cost import (  # noqa: E402
    PROTOCOL_WINDOWS,
    epoch_windows,
    mode_batches,
    paper_settings,
    step_cost,
)
from robustemg.augmentation.masks import (  # noqa: E402
    MaskBanks,
    make_mask_banks,
    parse_augmentation,
    training_masks,
)
from robustemg.data.windows import n_windows  # noqa: E402
from robustemg.evaluation.protocol import evaluate_dropout  # noqa: E402
from robustemg.models import build_model  # noqa: E402

#: (fs, n_samples, window, step, n_outputs, model options) of each size.
SIZES = {
    "paper": dict(fs=2048.0, n_samples=2458, window=410, step=20, n_outputs=65, options={},
                  windows_per_step=256, steps=4, protocol_segments=4),
    "tiny": dict(fs=120.0, n_samples=50, window=24, step=4, n_outputs=3,
                 options={"cnn3d": {"width": 0.25, "time_scale": 0.06},
                          "capsnet3d": {"width": 0.0625, "time_scale": 0.06}},
                 windows_per_step=14, steps=1, protocol_segments=2),
}


def tiny_segments(n_segments: int, size: dict, seed: int):
    """Random rectified segments of the size's shape (``random_prepared`` at its fs and length)."""
    return random_prepared(seed, n_segments, fs=size["fs"], duration_s=size["n_samples"] / size["fs"],
                           n_classes=size["n_outputs"])


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def exactness(model, segments, size: dict, device: str) -> tuple[float, float]:
    """(max |forward_windows - reference| / max |reference|, share of equal predictions)."""
    window, step = size["window"], size["step"]
    x = torch.from_numpy(segments.emg[:2, :, :, 1:7, 1:7].copy()).to(device)  # (2, G, T, 6, 6)
    model.eval()
    with torch.inference_mode():
        fast = model.forward_windows(x, window, step)  # (2, n_win, n_out)
        count = fast.shape[1]
        windows = torch.stack([x[:, :, w * step : w * step + window] for w in range(count)], 1)
        ref = torch.cat([model(chunk) for chunk in windows.flatten(0, 1).split(64)])
        ref = ref.reshape(fast.shape)
    model.train()
    error = float((fast - ref).abs().max() / ref.abs().max().clamp_min(1e-30))
    agree = float((fast.argmax(-1) == ref.argmax(-1)).float().mean())
    return error, agree


def peak_memory(device: str) -> float:
    """Peak bytes: CUDA's allocated peak since the last reset, else the process's peak RSS."""
    if device.startswith("cuda"):
        return float(torch.cuda.max_memory_allocated())
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024.0


def largest_batch(name, size, segments, masks, mode, k, start, cap, device, amp) -> tuple[int, float]:
    """Largest batch (doubling from ``start`` up to ``cap``) whose training step fits; its peak."""
    best, best_peak, batch = 0, float("nan"), start
    while batch <= cap:
        model = build_model(name, n_grids=2, n_times=size["window"], n_outputs=size["n_outputs"],
                            seed=0, **size["options"].get(name, {}))
        if device.startswith("cuda"):
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        try:
            step_cost(model, mode, k, batch, segments, masks, size["window"], size["step"], 1,
                      device=device, amp=amp)
        except torch.cuda.OutOfMemoryError:
            break
        finally:
            del model
        best, best_peak = batch, peak_memory(device)
        batch *= 2
    return best, best_peak


def protocol_seconds(model, segments, size: dict, n_segments: int, device: str) -> float:
    """Seconds of the full protocol for one subject, from a timed subset (one mask, centre)."""
    banks = make_mask_banks([0.5], n_train=1, n_test=1, seed=0)
    one = MaskBanks(train={0.5: banks.train[0.5]}, test={0.5: banks.test[0.5][:1]}, seed=banks.seed)
    subset = segments.select(np.arange(n_segments))
    geometry = dict(window_samples=size["window"], step_samples=size["step"], offsets="center",
                    rates=[0.5], batch_size=n_segments)
    evaluate_dropout(model, subset.select(np.arange(1)), one, **geometry)  # warm-up
    sync(device)
    t0 = time.perf_counter()
    evaluate_dropout(model, subset, one, **geometry)
    sync(device)
    per_window = (time.perf_counter() - t0) / (n_segments * n_windows(size["n_samples"], size["window"],
                                                                       size["step"]))
    return per_window * PROTOCOL_WINDOWS


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tiny", action="store_true", help="tiny sizes on the CPU (tests)")
    parser.add_argument("--device", default=None, help="default: cuda, or cpu with --tiny")
    parser.add_argument("--spans", nargs="+", type=int, default=[4, 13])
    parser.add_argument("--max-batch", type=int, default=None,
                        help="largest batch tried (default 16x the paper's, 4 with --tiny)")
    args = parser.parse_args(argv)
    size = SIZES["tiny" if args.tiny else "paper"]
    device = args.device or ("cpu" if args.tiny else "cuda")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("gpu_check: no CUDA device here; run with --tiny (CPU) or on a GPU machine")
    amp = device.startswith("cuda")  # bf16 autocast on the GPU; the CPU path stays float32
    torch.set_num_threads(1)
    if device.startswith("cuda"):
        name = torch.cuda.get_device_name(device)
    else:
        name = "CPU"
    print(machine_line(1))
    print(f"device: {device} ({name}); size: {'tiny (code path only)' if args.tiny else 'paper'}; "
          f"train autocast: {'bf16' if amp else 'off'}")
    start = time.perf_counter()
    paper = paper_settings()
    segments = tiny_segments(8, size, seed=0)
    per_segment = n_windows(size["n_samples"], size["window"], size["step"])
    wanted = set(args.spans) | {paper_settings(model=m).span_windows for m in ("cnn3d", "capsnet3d")}
    spans = sorted(k for k in wanted if k and k < per_segment) or [max(1, per_segment // 2)]
    banks = make_mask_banks([0.0, 0.1, 0.25, 0.5, 0.75], n_train=2, n_test=1, seed=0)
    masks = training_masks(parse_augmentation("combined"), banks)
    modes = [("windows", None), *(("span", k) for k in spans), ("sequence", None)]
    rows: list[tuple[str, str, str, str]] = []
    grid_seconds = 0.0
    for model_name in ("cnn3d", "capsnet3d"):
        def fresh(model_name=model_name):
            return build_model(model_name, n_grids=2, n_times=size["window"],
                               n_outputs=size["n_outputs"], seed=0,
                               **size["options"].get(model_name, {})).to(device)

        tf32 = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
        error, agree = exactness(fresh(), segments, size, device)
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32
        rows.append(("exact", model_name, "forward_windows vs per-window, fp32, TF32 off",
                     f"max rel diff {error:.1e}, predictions equal {agree:.1%}"))
        rate: dict[str, float] = {}
        for mode, k in modes:
            label = mode if mode != "span" else f"span{k}"
            batch = mode_batches(mode, k, size["windows_per_step"], per_segment)
            seconds, windows = step_cost(fresh(), mode, k, batch, segments, masks, size["window"],
                                         size["step"], size["steps"], device=device, amp=amp)
            rate[label] = windows / seconds
            rows.append(("train", model_name, f"{label}, batch {batch} ({windows} windows)",
                         f"{windows / seconds:,.0f} windows/s, {1000 * seconds:.0f} ms/step"))
        own = paper_settings(model=model_name)  # per_model applied
        paper_label = own.mode if own.mode != "span" else f"span{own.span_windows}"
        k = own.span_windows if own.mode == "span" else None
        if own.mode == "span" and k >= per_segment:  # --tiny segments are shorter
            k = spans[0]
        first = 1 if args.tiny else own.batch_size
        cap = args.max_batch or (4 if args.tiny else 16 * own.batch_size)
        batch, peak = largest_batch(model_name, size, segments, masks, own.mode, k,
                                    first, cap, device, amp)
        rows.append(("memory", model_name, f"largest {paper_label} batch (tried up to {cap})",
                     f"{batch} ({peak / 2**30:.2f} GiB peak)" if batch else "none fits"))
        protocol = protocol_seconds(fresh(), segments, size, size["protocol_segments"], device)
        rows.append(("protocol", model_name, "one subject (14.6 M windows), extrapolated",
                     f"{protocol / 3600:.2f} h"))
        train_rate = rate.get(paper_label, rate["sequence"])
        model_seconds = 0.0
        for aug in paper.augmentations:
            _, windows = epoch_windows(own, aug, own.mode, own.span_windows,
                                       own.batch_size, own.max_batches)
            model_seconds += paper.n_subjects * (paper.epochs * windows / train_rate + protocol)
        grid_seconds += model_seconds
        rows.append(("grid", model_name, f"paper.yaml ({paper_label}), {paper.n_subjects} subjects "
                     f"x {len(paper.augmentations)} augmentations", f"{model_seconds / 3600:,.1f} h"))
    rows.append(("grid", "both", "whole paper grid on this device", f"{grid_seconds / 3600:,.1f} h"))
    print("\n| check | model | what | result |")
    print("|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print(f"\ngpu_check: {time.perf_counter() - start:.0f} s wall")


if __name__ == "__main__":
    main()
