"""Time one training step and one evaluation pass of each model via ``forward_windows``.

Prints, per model: parameters, receptive field, windows per segment, the forward +
backward time of one batch (training mode, loss over all windows) and the forward time
in eval mode without gradients, the best of ``--repeats`` runs. Defaults are the demo
preset: 1024 Hz synthetic data (1.2 s segments = 1229 samples, 205-sample windows, step
10), 12 gestures, width 0.25, time_scale 0.5, batch 32, one thread.

    .venv/bin/python bench/bench_models.py
    .venv/bin/python bench/bench_models.py --width 1 --time-scale 1 --n-samples 2458 \
        --window 410 --step 20 --n-outputs 65 --batch 4      # paper size
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import repeat_times  # noqa: E402
from robustemg.data.windows import n_windows  # noqa: E402
from robustemg.models import MODELS, build_model  # noqa: E402


def best_time(function, repeats: int) -> float:
    """Best wall time of ``repeats`` calls, in seconds (after one warm-up call)."""
    return min(repeat_times(function, repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=sorted(MODELS))
    parser.add_argument("--width", type=float, default=0.25)
    parser.add_argument("--time-scale", type=float, default=0.5)
    parser.add_argument("--n-samples", type=int, default=1229)
    parser.add_argument("--window", type=int, default=205)
    parser.add_argument("--step", type=int, default=10)
    parser.add_argument("--n-outputs", type=int, default=12)
    parser.add_argument("--n-grids", type=int, default=2)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    generator = torch.Generator().manual_seed(0)
    x_seq = torch.rand(args.batch, args.n_grids, args.n_samples, 6, 6, generator=generator)
    count = n_windows(args.n_samples, args.window, args.step)
    target = torch.randint(0, args.n_outputs, (args.batch, 1), generator=generator)
    target = target.expand(args.batch, count)  # (batch, n_windows): one label per segment
    print(
        f"batch {args.batch} segments x {args.n_samples} samples, window {args.window}, "
        f"step {args.step} -> {count} windows/segment; width {args.width}, "
        f"time_scale {args.time_scale}, {args.n_outputs} outputs, {args.threads} thread(s)"
    )
    for name in args.models:
        model = build_model(
            name,
            n_grids=args.n_grids,
            n_times=args.window,
            n_outputs=args.n_outputs,
            width=args.width,
            time_scale=args.time_scale,
            seed=0,
        )
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)

        def train_step(model=model, optimizer=optimizer):
            model.train()
            optimizer.zero_grad(set_to_none=True)
            loss = model.loss(model.forward_windows(x_seq, args.window, args.step), target)
            loss.backward()
            optimizer.step()

        def eval_pass(model=model):
            model.eval()
            with torch.no_grad():
                model.forward_windows(x_seq, args.window, args.step)

        train_s = best_time(train_step, args.repeats)
        eval_s = best_time(eval_pass, args.repeats)
        print(
            f"{name:10s} params {model.n_parameters:>10,d}  min_times {model.min_times:4d}  "
            f"train step (fwd+bwd+Adam) {train_s * 1e3:8.1f} ms  "
            f"eval forward {eval_s * 1e3:8.1f} ms  "
            f"({args.batch * count / train_s:,.0f} windows/s training)"
        )


if __name__ == "__main__":
    main()
