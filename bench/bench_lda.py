"""The LDA baseline's cost beside the networks': training time per run and decision time per window.

For a grid file's settings (``--params``, default the demo) on random signed segments of
the prepared size (the costs depend on shapes only), at one thread (torch and BLAS):

- LDA: the closed-form fit on the combined training space (clean + 24 masked copies,
  the grid's training offsets; ``robustemg.models.lda.training.fit_lda``, training metrics
  included), the dropout protocol from clean features
  (``robustemg.evaluation.lda.evaluate_dropout_lda``), and ``forward`` of one window
  (features of the window + the linear map): the decision time per step of a decoder
  without caching;
- each network at the grid's model options: ``forward`` of one window (eval, no
  gradients) and one training step at the grid's batch size and mode (forward_windows
  + loss + backward + Adam); its training time per run is that step times the grid's
  steps per run (epochs x batches per epoch), an estimate that leaves out data loading.

Per-process CPU time (``time.process_time``) is printed beside wall time: on a shared,
loaded machine it is the steadier figure.

    PYTHONPATH=src .venv/bin/python bench/bench_lda.py
    PYTHONPATH=src .venv/bin/python bench/bench_lda.py --params params/paper.yaml --repeats 1 --networks
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line  # noqa: E402
from robustemg import models  # noqa: E402
from robustemg.augmentation import masks as augment  # noqa: E402
from robustemg.core.paths import repo_root  # noqa: E402
from robustemg.data import Segments  # noqa: E402
from robustemg.data.windows import n_windows, seconds_to_samples, window_params  # noqa: E402
from robustemg.evaluation.lda import evaluate_dropout_lda  # noqa: E402
from robustemg.experiment.config import load_run_config  # noqa: E402
from robustemg.models.lda.model import LDADecoder  # noqa: E402
from robustemg.models.lda.training import fit_lda  # noqa: E402


def timed(function, repeats: int, warmup: bool = True) -> tuple[float, float]:
    """Median wall and CPU seconds of ``repeats`` calls (after one warm-up call by default)."""
    if warmup:
        function()
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        function()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def signed_segments(n_segments: int, n_samples: int, n_classes: int, fs: float, seed: int) -> Segments:
    rng = np.random.default_rng(seed)
    return Segments(
        emg=rng.standard_normal((n_segments, 2, n_samples, 8, 8), dtype=np.float32),
        gesture=np.arange(n_segments) % n_classes,
        repetition=np.ones(n_segments, dtype=np.int64),
        fs=fs,
        subject="random",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params" / "demo.yaml"))
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per figure (median)")
    parser.add_argument("--window-repeats", type=int, default=200, help="calls per one-window figure")
    parser.add_argument("--networks", nargs="*", default=sorted(models.MODELS),
                        help="networks timed beside the LDA (none: the LDA alone)")
    args = parser.parse_args()
    torch.set_num_threads(1)

    # Random signals of the grid's shapes: a database grid is read as the database's
    # (2048 Hz, 65 gestures) without needing its files.
    synthetic = {"data.source": "synthetic"}
    os.environ.setdefault("ROBUSTEMG_DATA", tempfile.gettempdir())  # validated, never read
    cfg = load_run_config(args.params, model="lda", augmentation="combined", subject=1, overrides=synthetic)
    data = cfg["data"]
    fs = float(data["synthetic"].get("fs", 2048.0))
    n_classes = int(data["synthetic"].get("n_gestures", 65))
    n_samples = seconds_to_samples(data["duration_s"], fs)
    window, step = window_params(fs, cfg["windows"]["window_s"], cfg["windows"]["step_s"])
    n_train = n_classes * len(cfg["preprocess"]["train_repetitions"])
    n_test = n_classes * len(cfg["preprocess"]["test_repetitions"])
    train = signed_segments(n_train, n_samples, n_classes, fs, seed=0)
    test = signed_segments(n_test, n_samples, n_classes, fs, seed=1)
    banks = augment.make_mask_banks(augment.TEST_RATES, n_train=cfg["augment"]["n_train_masks"],
                                    n_test=cfg["augment"]["n_test_masks"], seed=0)
    masks = augment.training_masks("combined", banks)
    offsets = cfg["augment"]["train_offsets"]
    n_off = len(augment.resolve_offsets(offsets))
    n_items = len(masks) * n_train * n_windows(n_samples, window, step) * n_off
    print(machine_line(1) + "; BLAS limited to 1 thread")
    print(
        f"{Path(args.params).name}: {fs:g} Hz, {n_classes} classes, {n_train} training / {n_test} test "
        f"segments of {n_samples} samples, windows {window} every {step}; combined space "
        f"{len(masks)} copies x {n_off} offsets = {n_items:,} training windows"
    )
    x_window = torch.from_numpy(test.emg[:1, :, :window, 1:7, 1:7].copy())  # (1, 2, window, 6, 6)

    rows = []
    with threadpool_limits(1):
        lda = LDADecoder(n_grids=2, n_times=window, n_outputs=n_classes, **cfg["model_options"]["lda"])
        fit_wall, fit_cpu = timed(
            lambda: fit_lda(lda, train, masks=masks, offsets=offsets, window_samples=window,
                            step_samples=step),
            args.repeats,
            warmup=False,  # seconds-long calls: a warm-up would only double the bench's time
        )
        test_wall, test_cpu = timed(
            lambda: evaluate_dropout_lda(lda, test, banks, window_samples=window, step_samples=step,
                                         offsets=cfg["evaluate"]["offsets"]),
            args.repeats,
            warmup=False,
        )
        with torch.no_grad():
            dec_wall, dec_cpu = timed(lambda: lda(x_window), args.window_repeats)
        print(f"lda: fit (combined) {fit_wall:.2f} s wall, {fit_cpu:.2f} s CPU; dropout protocol "
              f"{test_wall:.2f} s wall, {test_cpu:.2f} s CPU")
        rows.append(("lda", sum(p.numel() for p in lda.parameters()), fit_cpu, None, dec_wall, dec_cpu))

        for name in args.networks:
            net_cfg = load_run_config(args.params, model=name, augmentation="combined", subject=1,
                                      overrides=synthetic)
            options = dict(net_cfg["model_options"][name])
            options.setdefault("time_scale", models.time_scale_for(fs))
            net = models.build_model(name, n_grids=2, n_times=window, n_outputs=n_classes, seed=0, **options)
            train_cfg = net_cfg["train"]
            batch = train_cfg["batch_size"]
            generator = torch.Generator().manual_seed(0)
            if train_cfg["mode"] == "windows":
                x = torch.rand(batch, 2, window, 6, 6, generator=generator)
                target = torch.randint(0, n_classes, (batch,), generator=generator)
                epoch_items = n_items
            else:
                x = torch.rand(batch, 2, n_samples, 6, 6, generator=generator)
                target = torch.randint(0, n_classes, (batch, 1), generator=generator)
                target = target.expand(batch, n_windows(n_samples, window, step))
                epoch_items = n_items // n_windows(n_samples, window, step)
            batches = -(-epoch_items // batch)
            if train_cfg["max_batches_per_epoch"]:
                batches = min(batches, train_cfg["max_batches_per_epoch"])
            steps = train_cfg["epochs"] * batches
            optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)

            def train_step(net=net, optimizer=optimizer, x=x, target=target, mode=train_cfg["mode"]):
                net.train()
                optimizer.zero_grad(set_to_none=True)
                scores = net(x) if mode == "windows" else net.forward_windows(x, window, step)
                net.loss(scores, target).backward()
                optimizer.step()

            step_wall, step_cpu = timed(train_step, args.repeats)
            net.eval()
            with torch.no_grad():
                dec_wall, dec_cpu = timed(lambda net=net: net(x_window), args.window_repeats)
            rows.append((name, net.n_parameters, step_cpu * steps, (steps, step_cpu), dec_wall, dec_cpu))

    print(f"\n{'model':10s} {'parameters':>11s} {'training / run (CPU s)':>24s} "
          f"{'decision / window (ms wall)':>28s} {'(ms CPU)':>9s}")
    for name, n_params, train_s, step_info, dec_wall, dec_cpu in rows:
        how = "closed form" if step_info is None else f"{step_info[0]} steps x {step_info[1] * 1e3:.0f} ms"
        print(f"{name:10s} {n_params:>11,d} {train_s:>10.2f}  {how:>13s} {dec_wall * 1e3:>28.3f} "
              f"{dec_cpu * 1e3:>9.3f}")
    lda_dec = rows[0][5]
    for name, _, train_s, _, _, dec_cpu in rows[1:]:
        print(f"{name} / lda: training {train_s / rows[0][2]:.0f}x, decision per window {dec_cpu / lda_dec:.0f}x (CPU)")


if __name__ == "__main__":
    main()
