"""Benchmark 1: the dropout protocol, sequence mode vs the window-by-window reference.

Both paths score the same subset of one full-size synthetic subject's prepared test
set at paper size (2048 Hz, 1.2 s segments of 2458 samples, 410-sample windows every
20 samples = 103 windows per segment) with paper-size models (seeded, untrained: the
cost depends on shapes only; CapsNet3D's capsule weights spread so that its scores are
not all ~0): ``--segments`` test segments x one 50% test mask x the
centre offset, through the real functions ``evaluate.evaluate_dropout`` (sequence
mode: one trunk pass per segment, ``forward_windows``) and
``_reference.evaluate_dropout_reference`` (one ``forward`` per window). The window-by-
window reference at full size would take days (CapsNet3D is ~3.4 GMAC per window),
so the full protocol (130 test segments x 103 windows x 9 offsets x 121 distinct
masks: 30 per rate at 10-75% plus the single empty mask of 0%) is extrapolated
from the measured per-window cost.

Prints per model: per-window cost of each path, the speed-up, the trunk's and the
head's shares of both (the head runs once per window in both paths, so it bounds the
speed-up however well the trunk's overlap is reused), whether the predictions are
identical (per-window argmax of ``forward_windows`` vs ``forward``,
and the two functions' confusion matrices), and the extrapolated wall time of the
full protocol for each path. Targets: at least 10x for CapsNet3D and 5x
for CNN3D. With ``--native`` both paths run with the models' fast paths off
(``robustemg.models.fast_paths(enabled=False)``).

    .venv/bin/python bench/bench_protocol.py
    .venv/bin/python bench/bench_protocol.py --segments 2 --source random --threads 2
    .venv/bin/python bench/bench_protocol.py --native   # fast paths off, for comparison
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    full_size_subject,
    machine_line,
    random_prepared,
    repeat_times,
    timed,
)
from robustemg.augmentation.masks import MaskBanks, make_mask_banks  # noqa: E402
from robustemg.data.windows import n_windows, window_params  # noqa: E402
from robustemg.evaluation.protocol import evaluate_dropout  # noqa: E402
from robustemg.models import build_model, fast_paths  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test oracles
from reference import evaluate_dropout_reference, prepare_subject  # noqa: E402

TARGETS = {"cnn3d": 5.0, "capsnet3d": 10.0}
FULL = {"segments": 130, "offsets": 9, "masks": 121}


def test_segments(source: str, seed: int):
    """The prepared test repetitions (2, 5) of the full-size synthetic subject, or random ones."""
    if source == "random":
        return random_prepared(seed, 130)
    return prepare_subject(full_size_subject(1)).test


def spread_capsule_weights_(model, seed: int) -> None:
    """Capsule weights scaled so that an untrained CapsNet's scores are O(0.1), not ~1e-3.

    At its Keras init the untrained CapsNet's 65 capsule lengths differ by less than
    float32 rounding for some windows, so the two paths' argmax could differ on exact
    ties; the tests scale ``W`` the same way (``randomise_`` in tests/test_models.py).
    """
    layer = getattr(model, "final_layer", None)
    if layer is None or not hasattr(layer, "W"):
        return
    std = 0.5 * layer.n_out / (layer.n_in * layer.d_in) ** 0.5
    with torch.no_grad():
        layer.W.normal_(0.0, std, generator=torch.Generator().manual_seed(seed))


def per_window_predictions(model, x_seq, window_samples, step_samples):
    """Argmax of forward_windows and of forward on each window, largest score gap, top-2 margin."""
    with torch.inference_mode():
        fast = model.forward_windows(x_seq, window_samples, step_samples)  # (S, W, n_out)
        slow = torch.stack(
            [
                model(x_seq[:, :, s : s + window_samples])
                for s in range(0, x_seq.shape[2] - window_samples + 1, step_samples)
            ],
            dim=1,
        )  # (S, W, n_out)
    top2 = slow.topk(2, dim=-1).values  # (S, W, 2)
    margin = float((top2[..., 0] - top2[..., 1]).min())
    return fast.argmax(-1), slow.argmax(-1), float((fast - slow).abs().max()), margin


def trunk_and_head_ms(model, x_seq, window_samples, step_samples, repeats=3):
    """Per-window ms of the trunk and of the head, in sequence mode and window by window.

    Sequence mode: ``model.trunk`` on the whole segment, and ``forward_windows`` minus
    that, per window. Window by window: ``model.trunk`` on one window, and ``model``
    minus that (medians over ``repeats`` calls, the first windows of the segment).
    The trunk's windows overlap (sequence mode computes each position once); the head
    runs once per window in both, on different inputs, so it has nothing to reuse.
    """
    count = n_windows(x_seq.shape[2], window_samples, step_samples)
    window = x_seq[:, :, :window_samples]
    with torch.inference_mode():
        trunk_seq = float(np.median(repeat_times(lambda: model.trunk(x_seq), repeats)))
        whole_seq = float(
            np.median(
                repeat_times(
                    lambda: model.forward_windows(x_seq, window_samples, step_samples), repeats
                )
            )
        )
        trunk_ref = float(np.median(repeat_times(lambda: model.trunk(window), 3 * repeats)))
        whole_ref = float(np.median(repeat_times(lambda: model(window), 3 * repeats)))
    per = 1e3 / (count * x_seq.shape[0])
    return {
        "trunk_seq": trunk_seq * per,
        "head_seq": (whole_seq - trunk_seq) * per,
        "trunk_ref": trunk_ref * 1e3,
        "head_ref": (whole_ref - trunk_ref) * 1e3,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["cnn3d", "capsnet3d"])
    parser.add_argument("--segments", type=int, default=1, help="test segments in the subset")
    parser.add_argument("--source", choices=("synthetic", "random"), default="synthetic")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--native",
        action="store_true",
        help="fast paths off: F.conv3d for every layer and FCCaps' autograd routing",
    )
    args = parser.parse_args()
    with fast_paths(enabled=not args.native):
        run(args)


def run(args: argparse.Namespace) -> None:
    """Time both protocol paths for each model and print the figures."""
    torch.set_num_threads(args.threads)
    print(machine_line(args.threads) + ("; fast paths OFF (--native)" if args.native else ""))

    test = test_segments(args.source, args.seed)
    window_samples, step_samples = window_params(test.fs)
    subset = test.select(np.arange(args.segments))
    per_segment = n_windows(subset.n_samples, window_samples, step_samples)
    banks = make_mask_banks([0.5], seed=args.seed)
    one_mask = MaskBanks(
        train={0.5: banks.train[0.5]}, test={0.5: banks.test[0.5][:1]}, seed=banks.seed
    )
    n_subset = args.segments * per_segment
    full_windows = FULL["segments"] * per_segment * FULL["offsets"] * FULL["masks"]
    print(
        f"test set {test.emg.shape} ({args.source}); subset {args.segments} segment(s) x 1 mask "
        f"(50%) x centre offset = {n_subset} windows of {window_samples} samples, step "
        f"{step_samples}; full protocol {FULL['segments']} x {per_segment} x {FULL['offsets']} x "
        f"{FULL['masks']} = {full_windows:,} windows"
    )
    geometry = dict(window_samples=window_samples, step_samples=step_samples, offsets="center")
    for name in args.models:
        model = build_model(name, n_grids=2, n_times=window_samples, n_outputs=65, seed=args.seed)
        model.eval()
        spread_capsule_weights_(model, args.seed)
        # Warm up (FFT plans, kernel spectra, oneDNN primitives) outside the timings.
        evaluate_dropout(model, subset.select(np.arange(1)), one_mask, rates=[0.5], **geometry)
        seq_s, seq = timed(
            lambda m=model: evaluate_dropout(m, subset, one_mask, rates=[0.5], **geometry)
        )
        ref_s, ref = timed(
            lambda m=model: evaluate_dropout_reference(m, subset, one_mask, rates=[0.5], **geometry)
        )
        same_confusion = np.array_equal(seq.confusion[0.5], ref.confusion[0.5])
        same_acc = np.array_equal(seq.per_mask["accuracy"], ref.per_mask["accuracy"])
        keep = torch.from_numpy(~one_mask.test[0.5][0])[None, :, None]  # (1, G, 1, 6, 6)
        x_seq = torch.from_numpy(subset.emg[..., 1:7, 1:7]) * keep
        fast, slow, gap, margin = per_window_predictions(model, x_seq, window_samples, step_samples)
        n_diff = int((fast != slow).sum())
        seq_w, ref_w = seq_s / n_subset, ref_s / n_subset
        ratio = ref_w / seq_w
        verdict = "meets" if ratio >= TARGETS[name] else "misses"
        print(
            f"{name:10s} sequence {seq_w * 1e3:8.3f} ms/window  reference {ref_w * 1e3:8.2f} "
            f"ms/window  speed-up {ratio:6.1f}x ({verdict} the {TARGETS[name]:.0f}x target)"
        )
        print(
            f"{'':10s} predictions identical: {n_diff == 0} ({n_diff} of {fast.numel()} "
            f"windows differ; max |score gap| {gap:.1e}, smallest top-2 margin {margin:.1e}); "
            "confusion matrices equal: "
            f"{same_confusion}; accuracies equal: {same_acc}"
        )
        costs = trunk_and_head_ms(model, x_seq[:1], window_samples, step_samples)
        line = (
            f"{'':10s} of which trunk {costs['trunk_seq']:.3f} vs {costs['trunk_ref']:.2f} "
            f"ms/window ({costs['trunk_ref'] / costs['trunk_seq']:.1f}x: the overlap the "
            "sequence mode reuses)"
        )
        if costs["head_seq"] > 0.05 * costs["trunk_seq"]:
            line += (
                f" and head {costs['head_seq']:.3f} vs {costs['head_ref']:.3f} ms/window (once "
                "per window in both paths): with a free trunk the speed-up would be at most "
                f"{(costs['trunk_ref'] + costs['head_ref']) / costs['head_seq']:.1f}x"
            )
        else:
            line += "; the head is under 5% of the trunk"
        print(line)
        print(
            f"{'':10s} full protocol extrapolated: sequence {seq_w * full_windows / 3600:8.1f} h, "
            f"reference {ref_w * full_windows / 3600:9.1f} h ({ref_w * full_windows / 86400:.1f} days)"
        )


if __name__ == "__main__":
    main()
