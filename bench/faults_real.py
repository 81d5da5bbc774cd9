"""The quality monitor and the fault models on real HD-sEMG (the FlexEMG recordings).

Uses ``<repo>/../shared/real/flexemg`` (a monopolar 16 x 4 array at 1 kHz,
10 trials of 28 s) and prints:

1. the mains frequency of the recordings (hum amplitude at 50 and 60 Hz);
2. false alarms: the monitor, fitted on five trials and scoring the other
   five (both ways round), channel by channel: the share of windows flagged,
   the criterion behind most flags, and the evidence (raw RMS of the
   band-passed signal and share of power below 10 Hz against the array's
   median), so a flag on a channel with a real contact problem is told from
   a false one;
3. recall on real backgrounds: each fault type injected into 25% of the
   electrodes (random masks) of the scored trials, recall and false-alarm
   rate over the windows (channels flagged on the clean trials left out);
4. interpolation quality: Pearson correlation between each band-passed
   (20-450 Hz) channel and the mean of its live 4-neighbours during movement.

Usage::

    PYTHONPATH=src .venv/bin/python bench/faults_real.py [--masks 5] [--seed 0] [--exclude '3,4 11,4']
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.signal

from robustemg.core.paths import repo_root
from robustemg.faults.injection import CONTACT_FAULTS, inject_fault
from robustemg.faults.quality import (
    CRITERIA,
    QualityMonitor,
    QualityThresholds,
    live_neighbour_mean,
)
from robustemg.simulation.realism import FLEXEMG_FS, flexemg_folder, read_flexemg_trials

FS = FLEXEMG_FS


def hum_amplitude(emg: np.ndarray, hz: float) -> float:
    """Median over channels of the amplitude (mV) at ``hz`` (Welch, 1 Hz bins)."""
    f, p = scipy.signal.welch(emg[:, 0].reshape(-1, emg.shape[2], 64).transpose(0, 2, 1), fs=FS, nperseg=1000)
    i = int(np.argmin(np.abs(f - hz)))
    return float(np.median(np.sqrt(2 * p[..., i] * (f[1] - f[0]))))


def two_fold(emg: np.ndarray, thresholds: QualityThresholds):
    """Monitor fitted on one half of the trials scoring the other, both ways: reports per trial."""
    halves = (np.arange(0, 5), np.arange(5, emg.shape[0]))
    out = [None] * emg.shape[0]
    monitors = [None] * emg.shape[0]
    for fit_idx, score_idx in (halves, halves[::-1]):
        monitor = QualityMonitor(FS, thresholds).fit(emg[fit_idx])
        report = monitor.score(emg[score_idx])
        for j, t in enumerate(score_idx):
            out[t] = (report.bad[j], report.criterion[j])
            monitors[t] = monitor
    return out, monitors


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--masks", type=int, default=5, help="random fault masks per fault type")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--recall-s", type=float, default=12.0,
                        help="seconds of each trial (from 4 s: rest, then gestures) the recall part scores")
    parser.add_argument("--exclude", default=None,
                        help="electrodes never faulted, 'row,col' 1-based separated by spaces (default: those "
                             "this version flags in > 1%% of the clean windows); a fixed set draws the same masks "
                             "for every version of the monitor")
    args = parser.parse_args(argv)
    folder = flexemg_folder(repo_root())
    if not folder.is_dir():
        print(f"{folder} is absent: nothing to measure")
        return 0
    t0 = time.perf_counter()
    emg, moving = read_flexemg_trials(folder)
    n_trials = emg.shape[0]
    print(f"{n_trials} trials {emg.shape[2] / FS:g} s each, 16 x 4 electrodes at {FS:g} Hz ({folder})")
    hum50, hum60 = hum_amplitude(emg, 50.0), hum_amplitude(emg, 60.0)
    mains = 60.0 if hum60 > hum50 else 50.0
    print(f"hum amplitude, median over channels: 50 Hz {1e3 * hum50:.1f} uV, 60 Hz {1e3 * hum60:.1f} uV "
          f"-> mains {mains:g} Hz")
    th = QualityThresholds(mains_hz=mains, high_hz=450.0)

    # 2. channel-by-channel flags on the clean trials.
    reports, monitors = two_fold(emg, th)
    bad = np.stack([r[0] for r in reports])[:, :, 0]  # (trials, windows, 16, 4)
    crit = np.stack([r[1] for r in reports])[:, :, 0]
    share = bad.mean(axis=(0, 1))
    sos = scipy.signal.butter(4, [20, 450], btype="band", fs=FS, output="sos")
    band = scipy.signal.sosfiltfilt(sos, emg[:, 0], axis=1)  # (trials, T, 16, 4)
    rms = np.sqrt(np.mean(band[:, 5000:25000] ** 2, axis=(0, 1)))
    f, p = scipy.signal.welch(emg[:, 0], fs=FS, nperseg=2000, axis=1)  # (trials, F, 16, 4)
    low = p[:, (f > 0) & (f < 10)].sum(axis=1) / p[:, f > 0].sum(axis=1)
    low = np.median(low, axis=0)
    print(f"\nfalse alarms: {bad.mean():.2%} of all channel-windows flagged; channels flagged in more than "
          "1% of windows (rows 1-16, columns 1-4 of arraymap):")
    print(f"  {'electrode':>9s} {'flagged':>8s} {'criterion':>10s} {'RMS/median':>10s} {'<10 Hz share':>12s}  trials")
    for r, c in sorted(zip(*np.nonzero(share > 0.01), strict=True), key=lambda rc: -share[rc]):
        reasons = crit[:, :, r, c][crit[:, :, r, c] > 0]
        main = CRITERIA[np.bincount(reasons).argmax() - 1] if reasons.size else "-"
        per_trial = bad[:, :, r, c].mean(axis=1)
        trials = ",".join(str(t + 1) for t in np.flatnonzero(per_trial > 0.05))
        print(f"  ({r + 1:2d}, {c + 1}) {share[r, c]:8.1%} {main:>10s} {rms[r, c] / np.median(rms):10.2f} "
              f"{low[r, c]:12.3f}  {trials}")
    print(f"  array median: RMS {1e3 * np.median(rms):.1f} uV, <10 Hz share {np.median(low):.3f}")

    # 3. recall with injected faults on real backgrounds (monopolar: channel = contact).
    excluded = np.zeros((1, 16, 4), dtype=bool)
    if args.exclude is None:
        for r, c in [tuple(rc) for rc in np.argwhere(share > 0.01)]:
            excluded[0, r, c] = True
    else:
        for rc in args.exclude.split():
            r, c = (int(v) for v in rc.split(","))
            excluded[0, r - 1, c - 1] = True
    rng = np.random.default_rng(args.seed)
    healthy = np.flatnonzero(~excluded.reshape(-1))
    print(f"\nrecall on real backgrounds: 25% of the electrodes ({16} of 64, random, never the "
          f"{int(excluded.sum())} {'excluded' if args.exclude else 'flagged'} ones), first {args.recall_s:g} s from 4 s of each trial, {args.masks} masks per fault, trials scored by the "
          "monitor fitted on the other half:")
    print(f"  {'fault':12s} {'recall':>7s} {'electrode':>9s} {'false alarms':>12s}")
    halves = (np.arange(0, 5), np.arange(5, n_trials))
    for fault in CONTACT_FAULTS:
        tp = fn = fp = tn = 0
        el_hit = el_n = 0
        for i in range(args.masks):
            mask = np.zeros((1, 16, 4), dtype=bool)
            mask.reshape(-1)[rng.choice(healthy, 16, replace=False)] = True
            for h, score_idx in enumerate(halves):
                monitor = monitors[score_idx[0]]
                part = emg[score_idx][:, :, 4000 : 4000 + int(args.recall_s * FS)]
                faulted = inject_fault(part, fault, mask, fs=FS, seed=1000 * i + h)
                rep = monitor.score(faulted.emg)
                b = rep.bad[:, 4:]  # after the first 0.2 s (the hysteresis' warm-up)
                truth = np.broadcast_to(faulted.affected, b.shape)
                ok = np.broadcast_to(~excluded, b.shape)
                tp += (b & truth).sum()
                fn += (~b & truth).sum()
                fp += (b & ~truth & ok).sum()
                tn += (~b & ~truth & ok).sum()
                el = b.any(axis=1)[:, faulted.affected]
                el_hit += el.sum()
                el_n += el.size
        print(f"  {fault:12s} {tp / (tp + fn):7.3f} {el_hit / el_n:9.3f} {fp / (fp + tn):12.4f}")

    # 4. interpolation from live neighbours during movement.
    live = ~excluded[0]
    interp, count = live_neighbour_mean(band, live)
    corr = np.full((n_trials, 16, 4), np.nan)
    for t in range(n_trials):
        x, y = band[t, moving[t]], interp[t, moving[t]]
        xc, yc = x - x.mean(axis=0), y - y.mean(axis=0)
        corr[t] = (xc * yc).sum(axis=0) / np.sqrt((xc**2).sum(axis=0) * (yc**2).sum(axis=0) + 1e-30)
    use = live & (count[0, 0] > 0)
    vals = corr[:, use]
    print(f"\ninterpolation from live 4-neighbours (20-450 Hz, movement, flagged channels left out): Pearson r "
          f"median {np.median(vals):.3f}, quartiles {np.quantile(vals, 0.25):.3f}-{np.quantile(vals, 0.75):.3f}, "
          f"min {vals.min():.3f} over {use.sum()} channels x {n_trials} trials")
    edge = use.copy()
    edge[1:-1, 1:-1] = False
    print(f"  inner channels median {np.median(corr[:, use & ~edge]):.3f}, edge channels median "
          f"{np.median(corr[:, edge]):.3f}")
    print(f"\n{time.perf_counter() - t0:.0f} s (machine shared and loaded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
