"""The quality monitor against the real contact problems of FlexEMG subject 1 (issue 26).

Uses ``<repo>/../shared/real/flexemg`` (or ``--folder``): subject 1's five
folders, 10 trials each (monopolar 16 x 4 at 1 kHz). For each folder the
monitor is fitted on five trials and scores the other five, both ways; and
fitted on session 1 (``001-Session1Train``, all ten trials) it scores
sessions 2 and 3. Printed:

1. the rule's broken trial-channels (raw RMS, mean removed, >= 10 x the
   trial's median channel, band-passed 20-450 Hz RMS >= 3 x the median, >= 95%
   of the power below 10 Hz), nearly flat ones (raw RMS <= 0.2 x the median)
   and mains-dominated ones (power within 2 Hz of the mains and its 3rd and
   5th harmonics >= 20% of the power above 20 Hz and >= 5 x the trial's median
   channel's share), and the monitor's recall of each: a trial-channel counts as
   found when flagged in >= 50% of its windows (the window-level recall beside);
   also the drifting ones that the rule does not call broken (raw RMS >= 5 x the
   median, >= 90% of the power below 10 Hz, band-passed below 3 x): real
   contacts that drift, which the monitor is meant to flag (not to mask);
2. false alarms: the share of the other channel-windows flagged (and masked),
   with the drifting trial-channels left out and counted in (both printed), and
   the criteria behind the flags;
3. the channel-by-channel table: per folder, the channels the rule finds,
   those the monitor flags (in >= 50% of a trial's windows), the fit-time
   reports (``bad_at_fit_``) and what each disagreement is.

Usage::

    PYTHONPATH=src .venv/bin/python bench/monitor_real.py [--folder DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.signal

from robustemg.core.paths import repo_root
from robustemg.faults.quality import CRITERIA, QualityMonitor, QualityThresholds
from robustemg.simulation.realism import FLEXEMG_FS, flexemg_folder, read_flexemg

FS = FLEXEMG_FS
FOLDERS = ("001-Session1Train", "001-Session1Test", "001-Session2Test", "001-Session3Train", "001-Session3Test")


def trial_rule(emg: np.ndarray, mains_hz: float = 60.0) -> dict[str, np.ndarray]:
    """The issue's per-trial statistics and classes, each (n_trials, 16, 4).

    emg : (n_trials, 1, T, 16, 4), mV.
    """
    x = emg[:, 0] - emg[:, 0].mean(axis=1, keepdims=True)  # (trials, T, 16, 4)
    raw = np.sqrt(np.mean(x**2, axis=1))
    sos = scipy.signal.butter(4, [20, 450], btype="band", fs=FS, output="sos")
    band = np.sqrt(np.mean(scipy.signal.sosfiltfilt(sos, x, axis=1) ** 2, axis=1))
    f, p = scipy.signal.welch(x, fs=FS, nperseg=1000, axis=1)  # (trials, F, 16, 4)
    low = p[:, f < 10].sum(axis=1) / p.sum(axis=1)
    hum_bins = np.zeros(f.shape, dtype=bool)
    for h in (1, 3, 5):
        hum_bins |= np.abs(f - h * mains_hz) <= 2
    hum = p[:, hum_bins].sum(axis=1) / p[:, f >= 20].sum(axis=1)
    med = lambda a: np.median(a.reshape(a.shape[0], -1), axis=1)[:, None, None]  # noqa: E731
    out = {"raw": raw / med(raw), "band": band / med(band), "low": low, "hum": hum / med(hum), "hum_share": hum}
    out["broken"] = (out["raw"] >= 10) & (out["band"] >= 3) & (low >= 0.95)
    out["flat"] = out["raw"] <= 0.2
    out["mains"] = (hum >= 0.2) & (out["hum"] >= 5)
    out["drifting"] = (out["raw"] >= 5) & (low >= 0.9) & ~out["broken"]
    return out


def score_split(fit: np.ndarray, score: np.ndarray, th: QualityThresholds):
    monitor = QualityMonitor(FS, th).fit(fit)
    rep = monitor.score(score)
    return monitor, rep


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=None, help="the FlexEMG folder (default <repo>/../shared/...)")
    args = parser.parse_args(argv)
    folder = args.folder or flexemg_folder(repo_root())
    if not folder.is_dir():
        print(f"{folder} is absent: nothing to measure")
        return 0
    t0 = time.perf_counter()
    th = QualityThresholds(high_hz=450.0)
    data = {}
    for name in FOLDERS:
        real = read_flexemg(folder, name)
        data[name] = (real.raw[..., real.arraymap][:, None], real.arraymap)
    arraymap = data[FOLDERS[0]][1]
    ch = lambda r, c: int(arraymap[r, c]) + 1  # noqa: E731  (1-based channel number)
    cases = []  # (label, fitted on, scored folder, scored trial indices, monitor, report)
    for name in FOLDERS:
        emg = data[name][0]
        for a, b in ((slice(0, 5), slice(5, 10)), (slice(5, 10), slice(0, 5))):
            monitor, rep = score_split(emg[a], emg[b], th)
            cases.append((f"{name} {a.start + 1}-{a.stop} -> {b.start + 1}-{b.stop}", name, np.arange(10)[b],
                          monitor, rep))
    for name in FOLDERS[2:]:
        monitor, rep = score_split(data[FOLDERS[0]][0], data[name][0], th)
        cases.append((f"{FOLDERS[0]} 1-10 -> {name} 1-10", name, np.arange(10), monitor, rep))
    rules = {name: trial_rule(data[name][0]) for name in FOLDERS}

    def tally(selected):
        counts = {k: [0, 0, 0, 0] for k in ("broken", "flat", "mains", "drifting")}  # found, n, hit, windows
        other = np.zeros(4)  # flagged windows, masked windows, windows, channels-with->=50%
        with_drift = np.zeros(3)  # the same with the drifting trial-channels counted as others
        why = np.zeros(len(CRITERIA) + 1)
        for _label, name, idx, _monitor, rep in selected:
            rule = rules[name]
            flagged = rep.flagged[:, 4:, 0]  # after the hysteresis' warm-up, (trials, N, 16, 4)
            share = flagged.mean(axis=1)
            special = np.zeros(share.shape, dtype=bool)
            for k in counts:
                cls = rule[k][idx]
                special |= cls
                counts[k][0] += int((share[cls] >= 0.5).sum())
                counts[k][1] += int(cls.sum())
                counts[k][2] += int(flagged.transpose(0, 2, 3, 1)[cls].sum())
                counts[k][3] += int(cls.sum()) * flagged.shape[1]
            ok = np.broadcast_to(~special[:, None], flagged.shape)
            other += [flagged[ok].sum(), rep.bad[:, 4:, 0][ok].sum(), ok.sum(), 0]
            why += np.bincount(rep.criterion[:, 4:, 0][ok & flagged], minlength=len(CRITERIA) + 1)
            ok_d = np.broadcast_to(~(special & ~rule["drifting"][idx])[:, None], flagged.shape)
            with_drift += [flagged[ok_d].sum(), rep.bad[:, 4:, 0][ok_d].sum(), ok_d.sum()]
        return counts, other, with_drift, why

    print(f"monitor defaults ({th.high_hz:g} Hz high edge), {len(cases)} fit -> score cases")
    for title, sel in (("within each folder (5 -> 5, both ways)", cases[:10]),
                       ("session 1 -> sessions 2 and 3", cases[10:]), ("all", cases)):
        counts, other, with_drift, why = tally(sel)
        print(f"\n{title}:")
        for k, (hit, n, wh, wn) in counts.items():
            rec = f"{hit / n:.3f}" if n else "-"
            wrec = f"{wh / wn:.3f}" if wn else "-"
            print(f"  {k:7s} trial-channels {n:3d}  recall {rec} (>= 50% of windows)  window recall {wrec}")
        print(f"  other channel-windows: flagged {other[0] / other[2]:.4f}, masked {other[1] / other[2]:.4f} "
              f"of {int(other[2])}")
        print(f"  other channel-windows, drifting ones counted in: flagged {with_drift[0] / with_drift[2]:.4f}, "
              f"masked {with_drift[1] / with_drift[2]:.4f} of {int(with_drift[2])}")
        print("  criteria behind the other flags (share of other channel-windows): " + ", ".join(
            f"{name} {why[i + 1] / other[2]:.4f}" for i, name in enumerate(CRITERIA) if why[i + 1]))

    print("\nchannel by channel (channel numbers 1-64 of the files; trials 1-10 of the scored folder):")
    for label, name, idx, monitor, rep in cases:
        rule = rules[name]
        share = rep.flagged[:, 4:, 0].mean(axis=1)  # (trials, 16, 4)
        masked = rep.bad[:, 4:, 0].mean(axis=1)
        flagged_tc = share >= 0.5
        print(f"\n  {label} (mains {monitor.mains_hz_:g} Hz)")
        for b in monitor.bad_at_fit_:
            print(f"    at fit: ch {ch(b['row'], b['col'])}: {b['evidence']}")
        rows = {}
        for j, t in enumerate(idx):
            for r, c in zip(*np.nonzero(flagged_tc[j] | rule["broken"][t] | rule["flat"][t] | rule["mains"][t]
                                               | rule["drifting"][t]),
                            strict=True):
                rows.setdefault((r, c), []).append((j, t))
        for (r, c), trials in sorted(rows.items(), key=lambda kv: ch(*kv[0])):
            parts = []
            for j, t in trials:
                kind = ("B" if rule["broken"][t, r, c] else "") + ("F" if rule["flat"][t, r, c] else "") + (
                    "M" if rule["mains"][t, r, c] else "") + ("D" if rule["drifting"][t, r, c] else "")
                crit = rep.criterion[j, 4:, 0, r, c]
                crit = crit[crit > 0]
                why = CRITERIA[np.bincount(crit).argmax() - 1] if crit.size else "-"
                parts.append(f"t{t + 1}:{kind or '.'}/{share[j, r, c]:.2f}/{masked[j, r, c]:.2f}/{why}"
                             f"(raw {rule['raw'][t, r, c]:.1f} band {rule['band'][t, r, c]:.1f} "
                             f"low {rule['low'][t, r, c]:.2f})")
            print(f"    ch {ch(r, c):2d} ({r + 1},{c + 1}): " + "; ".join(parts))
    print("\n  (t<trial>:<rule class B broken, F flat, M mains, D drifting, . none>/<share of windows flagged>/<masked>/"
          "<criterion behind most flags>(the rule's ratios to the trial's median channel))")
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
