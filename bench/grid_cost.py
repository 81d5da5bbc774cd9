"""The paper grid's training and test cost, from measured per-step costs and FLOP counts.

Per model at paper size (2048 Hz, 2458-sample segments, 410-sample windows every 20
samples = 103 per segment, 65 gestures, full-width seeded models on random prepared
data: the cost depends on shapes only), this script

- measures the per-process CPU time (``time.process_time``, one torch thread) of real
  :class:`robustemg.training.trainer.Trainer` steps in windows, span (``--spans``) and sequence
  mode, after one warm-up step, and turns it into CPU seconds per training window;
- counts the FLOPs of one training window in each mode (forward on the meta device
  with the layers' native convolutions, ``torch.utils.flop_counter``; a training step
  is counted as 3x its forward, the usual forward + backward rule) and of one
  sequence-mode test window;
- expands ``params/paper.yaml`` (epochs, batch size, mask copies per augmentation,
  9 shift patches, 195 training segments = 65 gestures x 3 repetitions per subject,
  19 subjects) into training windows per epoch and per run, and the dropout protocol
  (130 test segments x 103 windows x 9 offsets x 121 masks = 14.6 M windows per run);
- prints the training time per epoch and per run of every (model, augmentation) and
  the whole grid's, on this CPU (measured rates) and on one GPU extrapolated from the
  FLOP counts at ``--gpu-tflops`` achieved (an assumption, stated in the output), plus
  the same for the cheaper settings that cut it.

    PYTHONPATH=src .venv/bin/python bench/grid_cost.py
    PYTHONPATH=src .venv/bin/python bench/grid_cost.py --steps 1 --gpu-tflops 50
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line, random_prepared  # noqa: E402
from robustemg.augmentation.masks import make_mask_banks, parse_augmentation, training_masks  # noqa: E402
from robustemg.data.windows import n_windows, window_params  # noqa: E402
from robustemg.models import build_model  # noqa: E402
from robustemg.training.datasets import BatchLoader, SegmentDataset, SpanDataset, WindowDataset  # noqa: E402
from robustemg.training.trainer import TrainConfig, Trainer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FS, N_SAMPLES, N_OUTPUTS = 2048.0, 2458, 65
#: Per subject of the database: training segments (65 gestures x repetitions 1, 3, 4),
#: the protocol's test windows (130 segments x 103 windows x 9 offsets x 121 masks).
TRAIN_SEGMENTS = 195
PROTOCOL_WINDOWS = 130 * 103 * 9 * 121


@dataclass(frozen=True)
class Paper:
    """What the cost depends on in ``params/paper.yaml``."""

    models: tuple[str, ...]
    augmentations: tuple[str, ...]
    n_subjects: int
    epochs: int
    mode: str
    batch_size: int
    span_windows: int | None
    max_batches: int | None
    n_train_masks: int
    n_offsets: int


def paper_settings(path: Path = REPO / "params" / "paper.yaml", model: str | None = None) -> Paper:
    """The grid's settings, or those of ``model`` (its ``per_model`` section applied)."""
    from robustemg.experiment.config import load_grid

    os.environ.setdefault("ROBUSTEMG_DATA", "unused-for-costing")  # the file names no folder
    grid = load_grid(path)
    settings = grid.per_model.get(model, grid.settings) if model else grid.settings
    train, aug = settings["train"], settings["augment"]
    return Paper(
        models=tuple(grid.axes["model"]),
        augmentations=tuple(grid.axes["augmentation"]),
        n_subjects=len(grid.axes["subject"]),
        epochs=train["epochs"],
        mode=train["mode"],
        batch_size=train["batch_size"],
        span_windows=train["span_windows"],
        max_batches=train["max_batches_per_epoch"],
        n_train_masks=aug["n_train_masks"],
        n_offsets=9 if aug["train_offsets"] == "all" else 1,
    )


def n_copies(augmentation: str, n_train_masks: int) -> int:
    """Mask copies of an augmentation: 1 (clean, online), 1 + n (one rate), 1 + 4n (combined)."""
    spec = parse_augmentation(augmentation)
    return 1 if spec.online else 1 + n_train_masks * len(spec.mask_rates)


def epoch_windows(paper: Paper, augmentation: str, mode: str, span_windows: int | None,
                  batch_size: int, max_batches: int | None, per_segment: int = 103) -> tuple[int, int]:
    """(steps, training windows) of one epoch of one run."""
    if mode == "windows":
        per_item, items_per_segment = 1, per_segment
    elif mode == "sequence":
        per_item, items_per_segment = per_segment, 1
    else:
        items_per_segment = math.ceil(per_segment / span_windows)
        per_item = span_windows
    items = n_copies(augmentation, paper.n_train_masks) * TRAIN_SEGMENTS * paper.n_offsets
    items *= items_per_segment
    steps = math.ceil(items / batch_size)
    if max_batches is not None and steps > max_batches:
        steps, items = max_batches, max_batches * batch_size
    return steps, items * per_item


def forward_flops(model, n_samples: int, k: int) -> float:
    """FLOPs of one forward of a ``n_samples``-sample input scored as ``k`` windows (meta device)."""
    from torch.utils.flop_counter import FlopCounterMode

    meta = build_model_like(model).to("meta")
    x = torch.empty(1, meta.n_grids, n_samples, 6, 6, device="meta")
    with FlopCounterMode(display=False) as counter:
        features = meta.features(x)  # native convolutions: the arithmetic, not the FFT path
        c, h, w = features.shape[1], features.shape[3], features.shape[4]
        meta.head(torch.empty(k, c, meta.feature_times, h, w, device="meta"))
    return float(counter.get_total_flops())


def build_model_like(model):
    return build_model(type(model).__name__.lower(), **{**model.hparams, "seed": None})


def mode_batches(mode: str, k: int | None, windows_per_step: int, per_segment: int) -> int:
    if mode == "windows":
        return windows_per_step
    if mode == "sequence":
        return max(1, round(windows_per_step / per_segment))
    return max(1, round(windows_per_step / k))


def make_dataset(segments, mode: str, k: int | None, masks, window: int, step: int):
    geometry = {"window_samples": window, "step_samples": step}
    if mode == "windows":
        return WindowDataset(segments, masks=masks, **geometry)
    if mode == "sequence":
        return SegmentDataset(segments, masks=masks, **geometry)
    return SpanDataset(segments, masks=masks, span_windows=k, **geometry)


def step_cost(model, mode: str, k: int | None, batch: int, segments, masks, window: int, step: int,
              steps: int, *, device: str = "cpu", amp: bool = False) -> tuple[float, int]:
    """(seconds per step, windows per step) of Trainer steps after one warm-up step.

    CPU: per-process CPU time; CUDA: wall time (the epoch's ``.item()`` synchronises).
    """
    ds = make_dataset(segments, mode, k, masks, window, step)
    config = TrainConfig(mode=mode, span_windows=k, epochs=1, batch_size=batch, device=device,
                         amp=amp, lr=1e-4)
    trainer = Trainer(model, config, window_samples=window, step_samples=step, progress=False)
    loader = BatchLoader(ds, batch, seed=0, max_batches=1)
    trainer.fit(loader, resume=False)  # warm-up (allocator, FFT plans, cuDNN choices)
    loader.max_batches = steps
    trainer.config.epochs += 1
    clock = time.process_time if device == "cpu" else time.perf_counter
    if device != "cpu":
        torch.cuda.synchronize()
    t0 = clock()
    history = trainer.fit(loader, resume=False)
    seconds = clock() - t0
    return seconds / steps, int(history["n_windows"].iloc[-1]) // steps


def eval_cost(model, segments, window: int, step: int) -> float:
    """CPU seconds per test window of sequence-mode scoring (eval mode, no autograd)."""
    model.eval()
    x = torch.from_numpy(segments.emg[:1, :, :, 1:7, 1:7].copy())  # one centre-patch segment
    with torch.inference_mode():
        model.forward_windows(x, window, step)  # warm-up
        t0 = time.process_time()
        scores = model.forward_windows(x, window, step)
        seconds = time.process_time() - t0
    model.train()
    return seconds / scores.shape[1]


def hours(seconds: float) -> str:
    if seconds < 3600:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:,.1f} h" if seconds < 86400 * 3 else f"{seconds / 86400:,.0f} d"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--spans", nargs="+", type=int, default=[4, 13])
    parser.add_argument("--windows-per-step", type=int, default=16,
                        help="windows per measured step (CPU steps at full width take seconds)")
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--gpu-tflops", type=float, default=100.0,
                        help="achieved TFLOP/s assumed for the GPU extrapolation")
    args = parser.parse_args()
    torch.set_num_threads(1)
    paper = paper_settings()
    own = {name: paper_settings(model=name) for name in paper.models}  # per_model applied
    window, step = window_params(FS, 0.2, 0.01)
    per_segment = n_windows(N_SAMPLES, window, step)
    segments = random_prepared(0, 8, fs=FS, n_classes=N_OUTPUTS)
    banks = make_mask_banks([0.0, 0.1, 0.25, 0.5, 0.75], n_train=6, n_test=1, seed=0)
    masks = training_masks(parse_augmentation("combined"), banks)
    spans = sorted(set(args.spans) | {p.span_windows for p in own.values() if p.mode == "span"})
    modes = [("windows", None), *(("span", k) for k in spans), ("sequence", per_segment)]
    print(machine_line(1))
    print(f"paper.yaml: {paper.n_subjects} subjects x {len(paper.models)} models x "
          f"{len(paper.augmentations)} augmentations, {paper.epochs} epochs; " + "; ".join(
              f"{name}: mode {p.mode}{'' if p.mode != 'span' else f' k={p.span_windows}'}, "
              f"batch {p.batch_size}, max_batches_per_epoch {p.max_batches}"
              for name, p in own.items()))

    print("\nper training window, paper size, full width (CPU: measured process time, 1 thread)")
    print("| model | mode | CPU ms/window | train GFLOP/window | test: CPU ms, GFLOP/window |")
    print("|---|---|---|---|---|")
    rates: dict[tuple[str, str], tuple[float, float]] = {}  # (model, mode) -> (cpu s, flops)
    test_flops: dict[str, float] = {}
    test_cpu: dict[str, float] = {}
    for name in paper.models:
        model = build_model(name, n_grids=2, n_times=window, n_outputs=N_OUTPUTS, seed=0)
        test_flops[name] = forward_flops(model, N_SAMPLES, per_segment) / per_segment
        test_cpu[name] = eval_cost(model, segments, window, step)
        for mode, k in modes:
            label = mode if mode != "span" else f"span{k}"
            kk = 1 if mode == "windows" else k
            length = N_SAMPLES if mode == "sequence" else (kk - 1) * step + window
            flops = 3 * forward_flops(model, length, kk) / kk
            batch = mode_batches(mode, k, args.windows_per_step, per_segment)
            seconds, windows = step_cost(model, mode if mode != "span" else "span",
                                         k if mode == "span" else None, batch, segments, masks,
                                         window, step, args.steps)
            rates[(name, label)] = (seconds / windows, flops)
            print(f"| {name} | {label} | {1000 * seconds / windows:.1f} | {flops / 1e9:.2f} | "
                  f"{1000 * test_cpu[name]:.2f}, {test_flops[name] / 1e9:.2f} |", flush=True)

    gpu = args.gpu_tflops * 1e12
    print(f"\nparams/paper.yaml as it is: per run (one subject); GPU = FLOPs / {args.gpu_tflops:g} "
          "TFLOP/s achieved (assumed, not measured)")
    print("| model | augmentation | steps/epoch | windows/epoch | CPU/epoch | CPU/run (train) | "
          "CPU protocol | GPU/run (train + protocol) |")
    print("|---|---|---|---|---|---|---|---|")
    total_cpu = total_gpu = 0.0
    for name in paper.models:
        p = own[name]
        label = p.mode if p.mode != "span" else f"span{p.span_windows}"
        cpu_w, flops_w = rates[(name, label)]
        protocol_cpu = PROTOCOL_WINDOWS * test_cpu[name]
        protocol_gpu = PROTOCOL_WINDOWS * test_flops[name] / gpu
        for aug in paper.augmentations:
            steps, windows = epoch_windows(p, aug, p.mode, p.span_windows, p.batch_size,
                                           p.max_batches, per_segment)
            cpu_epoch = windows * cpu_w
            gpu_run = paper.epochs * windows * flops_w / gpu + protocol_gpu
            total_cpu += paper.n_subjects * (paper.epochs * cpu_epoch + protocol_cpu)
            total_gpu += paper.n_subjects * gpu_run
            print(f"| {name} | {aug} | {steps:,} | {windows:,} | {hours(cpu_epoch)} | "
                  f"{hours(paper.epochs * cpu_epoch)} | {hours(protocol_cpu)} | {hours(gpu_run)} |")
    print(f"whole grid ({paper.n_subjects} subjects): CPU (1 core) {hours(total_cpu)}, "
          f"one GPU {hours(total_gpu)}")

    def as_is(name):
        return own[name].mode, own[name].span_windows

    def clean_steps(name):  # the "0" run's steps per epoch in the model's own settings
        p = own[name]
        return epoch_windows(p, "0", p.mode, p.span_windows, p.batch_size, None, per_segment)[0]

    print("\ncutting it (whole grid, one GPU at the same FLOP rate; one CPU core in brackets):")
    cuts = [("as it is", as_is, lambda name: own[name].max_batches, 9)]
    for m, kk in modes:
        label = m if m != "span" else f"span{kk}"
        cuts.append((f"both models in {label} mode, the rest as it is",
                     lambda name, m=m, kk=kk: (m, kk), lambda name: own[name].max_batches, 9))
    cuts += [
        ("every augmentation at the '0' run's steps per epoch (max_batches_per_epoch; or "
         "'online' masks in place of 25 copies)", as_is, clean_steps, 9),
        ("... and the test protocol at the centre patch only (evaluate.offsets: center)",
         as_is, clean_steps, 1),
    ]
    for title, mode_of, budget_of, test_offsets in cuts:
        cpu = gpu_s = 0.0
        for name in paper.models:
            mode, k = mode_of(name)
            label = mode if mode != "span" else f"span{k}"
            cpu_w, flops_w = rates[(name, label)]
            p = own[name]
            for aug in paper.augmentations:
                _, windows = epoch_windows(p, aug, mode, k, p.batch_size, budget_of(name),
                                           per_segment)
                test = PROTOCOL_WINDOWS * test_offsets / 9
                cpu += paper.n_subjects * (paper.epochs * windows * cpu_w + test * test_cpu[name])
                gpu_s += paper.n_subjects * (paper.epochs * windows * flops_w
                                             + test * test_flops[name]) / gpu
        print(f"  {title}: {hours(gpu_s)} ({hours(cpu)})")


if __name__ == "__main__":
    main()
