"""Realism figures of the synthetic subject, through the real file -> load -> prepare path.

For each seed (subject) it writes a synthetic subject file, loads the 1.2 s
transient segments and prints

* the time to simulate + write, load and prepare,
* the power spectrum of the raw segments (Welch, averaged over channels and
  segments): the frequency of its peak and the share of power in 20-450 Hz,
* the accuracy of an LDA on per-channel RMS of 200 ms windows (step 10 ms)
  of the prepared signals, trained on repetitions 1, 3, 4 and tested on 2, 5,
* the same LDA when 10% / 25% of each grid's electrodes are dropped (zeroed)
  at test time, 10 random masks each: dropout hurts a model that never saw it.

``--settings demo`` uses the demo's small subject (12 gestures at 1024 Hz).

Usage::

    .venv/bin/python bench/synthetic_realism.py [--seeds 0 1 2 3] [--settings full|demo]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.signal
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis

from robustemg._reference import prepare_subject
from robustemg.data import Segments, load_subject
from robustemg.data.synthetic import simulate_recording, write_subject_file
from robustemg.windows import window_params, window_starts

SETTINGS = {
    "full": {},  # the simulator's defaults: 65 gestures x 5 repetitions at 2048 Hz
    "demo": {"n_gestures": 12, "fs": 1024.0, "movement_s": 3.0, "rest_s": 2.0},
}


def rms_features(seg: Segments) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel RMS of every 200 ms window (10 ms step) of every segment.

    Returns
    -------
    features : ndarray, shape (n_segments * n_windows, n_grids * 64)
    labels : ndarray, shape (n_segments * n_windows,)
    """
    window, step = window_params(seg.fs)
    x = seg.emg.reshape(
        seg.n_segments, seg.n_grids, seg.n_samples, 64
    )  # (n, g, t, 8, 8) -> (n, g, t, 64)
    x = x.transpose(0, 2, 1, 3).reshape(seg.n_segments, seg.n_samples, -1)  # -> (n, t, g*64)
    power = np.zeros((seg.n_segments, seg.n_samples + 1, x.shape[2]))
    np.cumsum(np.square(x, dtype=np.float64), axis=1, out=power[:, 1:])
    starts = window_starts(seg.n_samples, window, step)
    rms = np.sqrt((power[:, starts + window] - power[:, starts]) / window)  # (n, n_windows, g*64)
    return rms.reshape(-1, rms.shape[2]), np.repeat(
        seg.gesture, starts.size
    )  # -> (n*n_windows, g*64)


def spectrum(seg: Segments) -> tuple[float, float]:
    """Peak frequency (Hz) and share of power in 20-450 Hz of the raw segments."""
    x = seg.emg.reshape(
        seg.n_segments, seg.n_grids, seg.n_samples, 64
    )  # (n, g, t, 8, 8) -> (n, g, t, 64)
    freqs, psd = scipy.signal.welch(x, fs=seg.fs, nperseg=256, axis=2)
    psd = psd.mean(axis=(0, 1, 3))
    band = (freqs >= 20) & (freqs <= 450)
    return float(freqs[np.argmax(psd)]), float(psd[band].sum() / psd.sum())


def lda_scores(prepared, rng: np.random.Generator) -> dict[str, float]:
    x_train, y_train = rms_features(prepared.train)
    x_test, y_test = rms_features(prepared.test)
    lda = LinearDiscriminantAnalysis().fit(x_train, y_train)
    scores = {"lda": lda.score(x_test, y_test)}
    n_grids = prepared.train.n_grids
    for rate in (0.1, 0.25):
        accs = []
        for _ in range(10):
            keep = np.ones(64, dtype=bool)
            keep[rng.choice(64, round(rate * 64), replace=False)] = False
            accs.append(
                lda.score(x_test * np.tile(keep, n_grids), y_test)
            )  # same electrodes on both grids
        scores[f"drop{round(rate * 100)}"] = float(np.mean(accs))
    return scores


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--settings", choices=sorted(SETTINGS), default="full")
    parser.add_argument("--folder", default="/tmp", help="where the temporary subject files go")
    parser.add_argument(
        "--in-memory", action="store_true", help="also time simulate_recording alone (first seed)"
    )
    args = parser.parse_args(argv)
    kwargs = SETTINGS[args.settings]
    print(
        f"settings {args.settings}: {kwargs or 'simulator defaults (65 gestures x 5 reps, 2048 Hz)'}"
    )
    if args.in_memory:
        t0 = time.perf_counter()
        rec = simulate_recording(args.seeds[0], **kwargs)
        n = rec["class"].shape[1]
        print(f"simulate_recording (in memory): {time.perf_counter() - t0:.1f} s for {n} samples")
        del rec
    rows = []
    for seed in args.seeds:
        with tempfile.TemporaryDirectory(prefix="robustemg-realism-", dir=args.folder) as folder:
            t0 = time.perf_counter()
            path = write_subject_file(Path(folder) / "s1.mat", seed, **kwargs)
            t_write = time.perf_counter() - t0
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # a complete subject: nothing to report
                t0 = time.perf_counter()
                seg = load_subject(path, context_s=0.1)
                t_load = time.perf_counter() - t0
            t0 = time.perf_counter()
            prepared = prepare_subject(seg)
            t_prepare = time.perf_counter() - t0
            peak_hz, band_share = spectrum(seg)
            scores = lda_scores(prepared, np.random.default_rng(seed))
        rows.append(scores["lda"])
        print(
            f"seed {seed}: simulate+write {t_write:.1f} s, load {t_load:.1f} s, prepare {t_prepare:.1f} s "
            f"({seg.n_segments} segments); spectral peak {peak_hz:.0f} Hz, "
            f"20-450 Hz power {100 * band_share:.1f}%; LDA {100 * scores['lda']:.1f}% "
            f"(10% dropped: {100 * scores['drop10']:.1f}%, 25%: {100 * scores['drop25']:.1f}%)",
            flush=True,
        )
    print(
        f"LDA accuracy over seeds: mean {100 * np.mean(rows):.1f}%, range {100 * min(rows):.1f}-{100 * max(rows):.1f}%"
    )


if __name__ == "__main__":
    main()
