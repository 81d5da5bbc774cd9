"""Held-out accuracy against training CPU time and windows seen, per training mode.

For both models on two subjects, the real :class:`robustemg.training.trainer.Trainer` trains in
windows mode, span mode (``--spans``, windows per span) and sequence mode, each for the
same budget of **per-process CPU time** (``time.process_time`` with one torch thread:
the machine is shared, and CPU time is what load inflates least), with the same
constant learning rate, seeds, augmentation ("combined": the clean copy plus 24 masks,
9 shift patches) and about the same windows per step (``--windows-per-step``: windows
mode takes that many single windows, span mode that many / k spans, sequence mode
that many / windows-per-segment segments). Held-out accuracy (clean, centre patch, the
test repetitions 2 and 5) is measured at ``--checkpoints`` points spread over the
budget; evaluation time is not counted on the time axis.

Subjects:

- ``demo``: the subject of ``params/demo.yaml`` (8 gestures, 1024 Hz, windows every
  39 ms: 26 per segment, 24 training segments) with its models.
- ``paper``: the full synthetic subject (65 gestures, 2048 Hz, windows every 10 ms: 103
  per segment, all 195 training segments = 65 gestures x repetitions 1, 3, 4), with the
  demo's narrow models (CPU budget); held-out windows every ``--paper-eval-stride``-th.

The table gives, per (subject, model, mode): the training steps and windows taken in
the budget, CPU ms per step, the accuracy at each checkpoint (training CPU s / windows
seen), the best, and the training CPU time at the first checkpoint reaching
``--target`` (per subject), or "-" when none did.

    PYTHONPATH=src .venv/bin/python bench/time_to_accuracy.py
    PYTHONPATH=src .venv/bin/python bench/time_to_accuracy.py --subjects demo --budget-cnn 10
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line  # noqa: E402
from robustemg.experiment import run as experiment  # noqa: E402
from robustemg.experiment.config import load_run_config  # noqa: E402
from robustemg.training import datasets  # noqa: E402
from robustemg.training.trainer import TrainConfig, Trainer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "params" / "demo.yaml"

#: Overrides that turn the demo's settings into the paper-size synthetic subject.
PAPER_OVERRIDES = {
    "data.synthetic": {},  # simulate_recording's defaults: 65 gestures, 2048 Hz
    "data.folder": "data/bench",  # the bench's cached full-size subject (bench/common.py)
    "windows.step_s": 0.01,
}


@dataclass
class Curve:
    """One training's checkpoints."""

    subject: str
    model: str
    mode: str
    steps: int = 0
    windows: int = 0
    train_cpu: float = 0.0
    eval_cpu: float = 0.0
    points: list[tuple[float, int, float]] = field(default_factory=list)  # (cpu s, windows, acc)

    @property
    def best(self) -> float:
        return max(acc for _, _, acc in self.points)

    def time_to(self, target: float) -> float | None:
        """Training CPU seconds at the first checkpoint with accuracy >= target."""
        for cpu, _, acc in self.points:
            if acc >= target:
                return cpu
        return None


def subject_config(subject: str, model: str) -> dict:
    """The run config of ``model`` on ``subject`` ("demo" or "paper"), combined augmentation."""
    overrides = PAPER_OVERRIDES if subject == "paper" else {}
    return load_run_config(DEMO, model=model, augmentation="combined", subject=1, overrides=overrides)


def mode_settings(mode: str, windows_per_step: int, per_segment: int) -> dict:
    """``train.*`` overrides of one mode at about ``windows_per_step`` windows a step."""
    if mode == "windows":
        return {"train.mode": "windows", "train.batch_size": windows_per_step}
    if mode == "sequence":
        return {"train.mode": "sequence", "train.batch_size": max(1, round(windows_per_step / per_segment))}
    k = int(mode.removeprefix("span"))
    return {
        "train.mode": "span",
        "train.span_windows": k,
        "train.batch_size": max(1, round(windows_per_step / k)),
    }


@torch.inference_mode()
def held_out_accuracy(model, batches, window_samples: int, step_samples: int) -> float:
    """Window accuracy over ready (x, y) segment batches, eval mode."""
    was_training = model.training
    model.eval()
    correct = total = 0
    for x, y in batches:
        pred = model.forward_windows(x, window_samples, step_samples).argmax(dim=-1)
        correct += int((pred == y).sum())
        total += y.numel()
    model.train(was_training)
    return correct / total


def held_out_batches(run, stride: int, batch: int = 16):
    """Clean centre-patch test segments with labels of every ``stride``-th window."""
    step = run.step_samples * stride
    ds = datasets.SegmentDataset(
        run.prepared.test, window_samples=run.window_samples, step_samples=step, offsets="center"
    )
    loader = datasets.BatchLoader(ds, batch, shuffle=False)
    return list(loader), step


def train_curve(cfg, run, banks, mode, budget, n_checkpoints, eval_batches, eval_step, subject) -> Curve:
    """Train one mode for ``budget`` CPU seconds, one step per Trainer epoch."""
    cfg = dict(cfg)
    cfg["train"] = {**cfg["train"], "max_batches_per_epoch": 1, "epochs": 1, "lr_decay": None,
                    "device": "cpu"}
    train_loader, _ = experiment.build_loaders(cfg, run, banks)
    model = experiment.make_model(cfg, run)
    config = TrainConfig.from_section(cfg["train"])
    trainer = Trainer(model, config, window_samples=run.window_samples,
                      step_samples=run.step_samples, progress=False)
    curve = Curve(subject, cfg["model"], mode)
    marks = [budget * (i + 1) / n_checkpoints for i in range(n_checkpoints)]
    curve.points.append((0.0, 0, held_out_accuracy(model, eval_batches, run.window_samples, eval_step)))
    while marks:
        t0 = time.process_time()
        trainer.fit(train_loader, resume=False)  # one more step (epoch) on the same optimiser
        curve.train_cpu += time.process_time() - t0
        trainer.config.epochs += 1
        curve.steps += 1
        curve.windows += int(trainer.history["n_windows"].iloc[-1])
        if curve.train_cpu >= marks[0]:
            while marks and curve.train_cpu >= marks[0]:
                marks.pop(0)
            t1 = time.process_time()
            acc = held_out_accuracy(model, eval_batches, run.window_samples, eval_step)
            curve.eval_cpu += time.process_time() - t1
            curve.points.append((curve.train_cpu, curve.windows, acc))
    return curve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--subjects", nargs="+", default=["demo", "paper"], choices=["demo", "paper"])
    parser.add_argument("--models", nargs="+", default=["cnn3d", "capsnet3d"])
    parser.add_argument("--spans", nargs="+", type=int, default=[4, 13], help="windows per span")
    parser.add_argument("--windows-per-step", type=int, default=104)
    parser.add_argument("--lr", type=float, default=0.004, help="constant Adam lr, every mode")
    parser.add_argument("--budget-cnn", type=float, default=15.0, help="training CPU s per run")
    parser.add_argument("--budget-capsnet", type=float, default=35.0)
    parser.add_argument("--checkpoints", type=int, default=6)
    parser.add_argument("--paper-eval-stride", type=int, default=10)
    parser.add_argument("--target", nargs=2, action="append", metavar=("SUBJECT", "ACC"),
                        help="accuracy to reach per subject (default demo 0.5, paper 0.1)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    targets = {"demo": 0.5, "paper": 0.1}
    for subject, acc in args.target or []:
        targets[subject] = float(acc)
    modes = ["windows", *(f"span{k}" for k in args.spans), "sequence"]
    start = time.process_time()
    print(machine_line(1))
    print("time axis: training CPU seconds of this process (time.process_time), one torch thread;"
          f" constant lr {args.lr}, seed 0, augmentation combined, ~{args.windows_per_step} windows/step")
    curves: list[Curve] = []
    for subject in args.subjects:
        for model in args.models:
            cfg = subject_config(subject, model)
            cfg["train"] = {**cfg["train"], "lr": args.lr}
            run = experiment.load_run_data(cfg)
            banks = experiment.make_banks(cfg, run.n_grids)
            per_segment = 1 + (run.prepared.train.n_samples - run.window_samples) // run.step_samples
            stride = args.paper_eval_stride if subject == "paper" else 1
            eval_batches, eval_step = held_out_batches(run, stride)
            budget = args.budget_cnn if model == "cnn3d" else args.budget_capsnet
            n_eval = sum(int(y.numel()) for _, y in eval_batches)
            print(f"\n{subject}: {run.n_outputs} gestures, {run.fs:g} Hz, {per_segment} windows per "
                  f"segment, {run.prepared.train.n_segments} training segments, {n_eval} held-out "
                  f"windows; {model}, {budget:g} CPU s per mode, target {targets[subject]}", flush=True)
            for mode in modes:
                if mode.startswith("span") and int(mode[4:]) >= per_segment:
                    continue
                mode_cfg = {**cfg, "train": dict(cfg["train"])}
                for key, value in mode_settings(mode, args.windows_per_step, per_segment).items():
                    mode_cfg["train"][key.split(".")[1]] = value
                curve = train_curve(mode_cfg, run, banks, mode, budget, args.checkpoints,
                                    eval_batches, eval_step, subject)
                curves.append(curve)
                hit = curve.time_to(targets[subject])
                points = " ".join(f"{acc:.2f}@{cpu:.0f}s/{w / 1000:.1f}k" for cpu, w, acc in curve.points[1:])
                print(f"  {mode:>9}: {curve.steps:4d} steps {curve.windows:7d} windows "
                      f"{1000 * curve.train_cpu / curve.steps:6.0f} ms/step | best {curve.best:.3f} | "
                      f"to {targets[subject]}: {'-' if hit is None else f'{hit:.1f} s'} | {points}",
                      flush=True)
            del run
    print("\n| subject | model | mode | steps | windows | CPU ms/step | best acc | final acc | "
          "CPU s to target |")
    print("|---|---|---|---|---|---|---|---|---|")
    for c in curves:
        hit = c.time_to(targets[c.subject])
        print(f"| {c.subject} | {c.model} | {c.mode} | {c.steps} | {c.windows} | "
              f"{1000 * c.train_cpu / c.steps:.0f} | {c.best:.3f} | {c.points[-1][2]:.3f} | "
              f"{'not reached' if hit is None else f'{hit:.1f}'} (target {targets[c.subject]}) |")
    print(f"\nwhole bench: {time.process_time() - start:.0f} CPU s "
          f"(evaluation {sum(c.eval_cpu for c in curves):.0f} s of it)")


if __name__ == "__main__":
    main()
