"""Contact faults in the streaming decoder: detection latency, the monitor's step cost, accuracy.

Three measurements (issue 27's targets, reported, not asserted):

1. Detection latency of :class:`robustemg.realtime.StreamingQuality` (the fitted
   ``QualityMonitor`` fed 20-sample chunks) per fault type (flat, powerline,
   saturation, motion, intermittent): a paper-size array (2 grids of 8 x 8 at
   2048 Hz) of band-limited EMG-like signal with a per-contact source and a shared
   one, a gesture envelope (rest, movement), the monitor fitted on 4 such segments;
   in each of ``--trials`` scored segments the fault starts at a random time on 25%
   of the decoded 6x6 patch (the paper's test mask at 25%), and the latency of an
   electrode is the time from the onset to the end of the chunk after which it is
   flagged. Median over electrodes and trials; the share never flagged within 1 s.
   Targets: <= 100 ms for flat, powerline, saturation; <= 250 ms for motion,
   intermittent.
2. The monitor's cost per step: ``StreamingDecoder.push`` at paper size (seeded
   untrained CNN3D and CapsNet3D, 410-sample windows, 20-sample steps, ``--threads``
   torch threads) with and without ``quality``: p50 and p99, and the mean added per
   step (a monitor window of 102 samples ends every 5.1 steps, where the whole
   window's features and decision are computed). Targets: the monitor adds <= 0.5 ms
   a step; p99 < 9.77 ms (the signal's 20 samples).
   ``bench/stream_monitor_cost.py`` times the same with the CPU time beside the wall
   time, and against an older revision's monitor on the same chunks.
3. Accuracy under ``powerline`` on 25% of the patch, from the middle of each test
   segment's labelled part: the majority decisions at the end of the labelled part
   with the monitor and ``zero`` (and ``interpolate``), without a monitor, and with
   the true faulty electrodes zeroed from the onset (the paper's zero dropout at
   25%). The model: ``--model-state`` (a saved model) with ``--params`` (its grid
   file), else the demo grid's LDA with the combined augmentation, fitted here in
   closed form (seconds; a trained network needs minutes of CPU).

    .venv/bin/python bench/stream_faults.py --quick
    .venv/bin/python bench/stream_faults.py --trials 8 --steps 400 --threads 2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.signal
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line  # noqa: E402
from robustemg.augmentation.masks import make_mask_banks  # noqa: E402
from robustemg.faults.injection import inject_fault  # noqa: E402
from robustemg.faults.quality import QualityMonitor  # noqa: E402
from robustemg.models import build_model  # noqa: E402
from robustemg.realtime import StreamingDecoder, StreamingQuality  # noqa: E402

FS = 2048.0
FAULTS = ("flat", "powerline", "saturation", "motion", "intermittent")
TARGET_MS = {"flat": 100, "powerline": 100, "saturation": 100, "motion": 250, "intermittent": 250}


def emg_like(n_seg: int, seconds: float, seed: int) -> np.ndarray:
    """(n_seg, 2, T, 8, 8) mV: shared + own band-limited sources, rest then movement (x4)."""
    rng = np.random.default_rng(seed)
    t = int(seconds * FS)
    sos = scipy.signal.butter(4, [20, 450], btype="band", fs=FS, output="sos")
    common = scipy.signal.sosfilt(sos, rng.standard_normal((n_seg, 2, t, 1, 1)), axis=2)
    own = scipy.signal.sosfilt(sos, rng.standard_normal((n_seg, 2, t, 8, 8)), axis=2)
    envelope = np.where(np.arange(t) < 0.3 * t, 1.0, 4.0)[None, None, :, None, None]
    gain = rng.uniform(0.5, 2.0, (1, 2, 1, 8, 8))
    return 0.02 * gain * envelope * (common + 0.5 * own) + rng.uniform(-1, 1, (1, 2, 1, 8, 8))


def patch_mask(rate: float, seed: int) -> np.ndarray:
    bank = make_mask_banks([rate], n_train=1, n_test=1, seed=seed, n_grids=2).test[rate][0]
    mask = np.zeros((2, 8, 8), dtype=bool)
    mask[:, 1:7, 1:7] = np.broadcast_to(np.asarray(bank, dtype=bool), (2, 6, 6))
    return mask


def latency(trials: int, seed: int) -> None:
    print("1. detection latency (StreamingQuality, 20-sample chunks, 25% of the 6x6 patch)")
    monitor = QualityMonitor(FS).fit(emg_like(4, 3.0, seed))
    rng = np.random.default_rng(seed + 1)
    for fault in FAULTS:
        lat, missed, early = [], 0, 0
        t0 = time.perf_counter()
        for trial in range(trials):
            clean = emg_like(1, 3.0, seed + 100 + trial)
            mask = patch_mask(0.25, trial)
            onset = int(rng.uniform(1.2, 1.8) * FS)
            faulted = inject_fault(clean, fault, mask, fs=FS, seed=trial).emg
            x = clean.copy()
            x[:, :, onset:] = faulted[:, :, onset:]
            sq = StreamingQuality(monitor)
            first = np.full(mask.shape, -1)
            at_onset = np.zeros(mask.shape, dtype=bool)
            for a in range(0, x.shape[2] - 19, 20):
                sq.push(x[0, :, a : a + 20])
                if a < onset <= a + 20:
                    at_onset = sq.bad.copy()  # already flagged when the fault starts (a false alarm)
                if a + 20 > onset:
                    first[(first < 0) & sq.bad & ~at_onset] = a + 20
            got = first[mask]
            ok = (got > onset) & (got <= onset + FS)
            early += int(at_onset[mask].sum())
            missed += int((~ok).sum()) - int(at_onset[mask].sum())
            lat += list(1e3 * (got[ok] - onset) / FS)
        n = trials * int(mask.sum())
        med = np.median(lat) if lat else float("nan")
        verdict = "meets" if med <= TARGET_MS[fault] else "misses"
        print(f"  {fault:12s} median {med:6.1f} ms  (p90 {np.percentile(lat, 90) if lat else float('nan'):6.1f})  "
              f"{missed}/{n} not flagged within 1 s, {early} flagged at the onset already  target <= {TARGET_MS[fault]} ms: {verdict}  "
              f"[{time.perf_counter() - t0:.0f} s]")


def step_cost(steps: int, threads: int, seed: int) -> None:
    torch.set_num_threads(threads)
    print(f"2. step cost at paper size ({threads} torch thread(s), {steps} steps after the first window)")
    monitor = QualityMonitor(FS).fit(emg_like(2, 2.0, seed))
    signal = emg_like(1, (410 + 20 * (steps + 1)) / FS + 0.01, seed + 7)[0]
    for name in ("cnn3d", "capsnet3d"):
        model = build_model(name, seed=0).eval()
        out = {}
        for label, quality in (("without", None), ("with", monitor)):
            dec = StreamingDecoder(model, fs=FS, mean=np.zeros((2, 8, 8)), std=np.full((2, 8, 8), 0.05),
                                   window_samples=410, step_samples=20, quality=quality)
            times = []
            for a in range(0, signal.shape[1] - 19, 20):
                t0 = time.perf_counter()
                scores = dec.push(signal[:, a : a + 20])
                if scores is not None:
                    times.append(time.perf_counter() - t0)
            out[label] = 1e3 * np.asarray(times[-steps:])
        for label, t in out.items():
            p50, p99 = np.percentile(t, [50, 99])
            print(f"  {name:9s} {label:7s} quality: p50 {p50:5.2f}  p99 {p99:5.2f}  mean {t.mean():5.2f} ms"
                  f"  (p99 < 9.77 ms: {'yes' if p99 < 9.77 else 'NO'})")
        # The monitor alone on the same chunks: on a loaded machine the decoder's own spread hides
        # a difference of the two decoders' times.
        sq = StreamingQuality(monitor)
        alone = []
        for a in range(0, signal.shape[1] - 19, 20):
            t0 = time.perf_counter()
            sq.push(signal[:, a : a + 20])
            alone.append(time.perf_counter() - t0)
        alone = 1e3 * np.asarray(alone[-steps:])
        p50, p99 = np.percentile(alone, [50, 99])
        print(f"  {name:9s} the monitor alone (StreamingQuality.push): p50 {p50:5.2f}  p99 {p99:5.2f}  "
              f"mean {alone.mean():5.2f} ms a step (a window ends every {102 / 20:.1f} steps)")
        added = out["with"].mean() - out["without"].mean()
        print(f"  {name:9s} monitor adds {added:5.2f} ms a step on average, "
              f"{np.percentile(out['with'], 50) - np.percentile(out['without'], 50):5.2f} at p50, "
              f"{np.percentile(out['with'], 99) - np.percentile(out['without'], 99):5.2f} at p99 "
              f"(target <= 0.5 ms)")


def accuracy(model_state: str | None, params: str | None, segments: int | None, seed: int) -> None:
    from robustemg.core.paths import repo_root
    from robustemg.experiment.config import load_run_config
    from robustemg.experiment.run import load_run_data, make_banks, make_model, train_model
    from robustemg.models import load_model
    from robustemg.realtime.fault_replay import OracleMask, replay_fault
    from robustemg.sources import get_source

    params = params or str(repo_root() / "params" / "demo.yaml")
    if model_state:
        model = load_model(model_state)
        cfg = load_run_config(params, model=model.name, augmentation="combined", subject=1)
    else:
        cfg = load_run_config(params, model="lda", augmentation="combined", subject=1)
    run = load_run_data(cfg, keep_segments=True)
    if not model_state:
        model = make_model(cfg, run)
        train_model(cfg, run, model, make_banks(cfg, run.n_grids), progress=False)
    pre = cfg["preprocess"]
    source = get_source(cfg["data"]["source"])
    train_reps, _ = source.splits(cfg["data"], 1, pre)
    test = run.segments.select(np.flatnonzero(np.isin(run.segments.repetition, pre["test_repetitions"])))
    if segments:
        test = test.select(np.arange(min(segments, test.n_segments)))
    fs = run.segments.fs
    monitor = QualityMonitor(fs).fit(run.segments.select_repetitions(train_reps).emg)
    g, rows, cols = monitor.shape
    mask = np.zeros((g, rows, cols), dtype=bool)
    r0, c0 = (rows - 6) // 2, (cols - 6) // 2
    mask[:, r0 : r0 + 6, c0 : c0 + 6] = patch_mask(0.25, seed)[:, 1:7, 1:7]
    onset = test.context_samples + test.labelled_samples // 2
    faulted = inject_fault(test.emg, "powerline", mask, fs=fs, seed=seed)
    stream = np.array(test.emg, dtype=np.float64)
    stream[:, :, onset:] = faulted.emg[:, :, onset:]
    common = dict(fs=fs, mean=run.prepared.mean, std=run.prepared.std, low_hz=pre["low_hz"], high_hz=pre["high_hz"],
                  order=pre["order"], window_samples=run.window_samples, step_samples=run.step_samples)
    oracle = StreamingDecoder(model, **common, quality=monitor)
    oracle.quality = OracleMask(faulted.affected, onset)
    decoders = {"monitor + zero": StreamingDecoder(model, **common, quality=monitor, mitigation="zero"),
                "monitor + interpolate": StreamingDecoder(model, **common, quality=monitor, mitigation="interpolate"),
                "no monitor": StreamingDecoder(model, **common),
                "zero dropout (true electrodes)": oracle}
    t0 = time.perf_counter()
    result = replay_fault(decoders, test, stream, faulted.affected, onset)
    print(f"3. powerline on 25% of the patch from the middle of the labelled part: {cfg['model']}-"
          f"{cfg['augmentation']} ({'--model-state ' + model_state if model_state else 'fitted here'}), "
          f"{test.n_segments} test segments at {fs:g} Hz [{time.perf_counter() - t0:.0f} s]")
    for name, row in result.accuracy().iterrows():
        print(f"  {name:32s} decisions before the fault {row['correct_before']:6.1%}  after {row['correct_after']:6.1%}")
    lat = result.latency_ms["latency_ms"]
    print(f"  detection: median {lat.median():.1f} ms, {lat.notna().mean():.0%} of (electrode, segment) flagged")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="3 trials, 150 steps, 16 test segments")
    p.add_argument("--trials", type=int, default=8)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--segments", type=int, help="test segments in part 3 (default all)")
    p.add_argument("--model-state", help="part 3's model (robustemg.models.save_model)")
    p.add_argument("--params", help="the grid file of --model-state's data (default params/demo.yaml)")
    p.add_argument("--parts", default="123", help="which parts to run (default 123)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if args.quick:
        args.trials, args.steps, args.segments = 3, 150, args.segments or 16
    print(machine_line(args.threads))
    if "1" in args.parts:
        latency(args.trials, args.seed)
    if "2" in args.parts:
        step_cost(args.steps, args.threads, args.seed)
    if "3" in args.parts:
        accuracy(args.model_state, args.params, args.segments, args.seed)


if __name__ == "__main__":
    main()
