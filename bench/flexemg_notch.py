"""Does the mains notch matter on the FlexEMG recordings? Mains power, and a small decoder with and without it.

Prints, for subject 1: the share of the 10-450 Hz band-passed power within +/-1 Hz of
60 Hz and its harmonics (per session), then the window accuracy of a per-electrode
RMS + shrinkage-LDA decoder (scikit-learn, 200 ms windows every 50 ms, rest included)
trained on each training session and tested on every session's test trials, with the
preprocessing of the grids (band-pass, z-score from the training trials) and with
``notch_hz`` 60 added. The project's own LDA and networks run the same comparison
through the grid once they take the 16x4 array; this is the quick check.

Run: ``PYTHONPATH=src OMP_NUM_THREADS=1 python bench/flexemg_notch.py [FLEXEMG_FOLDER]``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis

from robustemg.data.flexemg import read_session
from robustemg.preprocessing.prepare import apply_zscore, bandpass, fit_zscore

FS = 1000.0


def mains_share(emg: np.ndarray) -> float:
    """Share of power within +/-1 Hz of 60 Hz harmonics (10-450 Hz band), emg (n, t, 16, 4)."""
    x = bandpass(emg[:, None], FS, high_hz=450.0, crop_samples=250)[:, 0]
    spectrum = np.abs(np.fft.rfft(x, axis=1)) ** 2
    freqs = np.fft.rfftfreq(x.shape[1], 1 / FS)
    band = (freqs >= 10) & (freqs <= 450)
    mains = band & (np.abs(freqs - 60 * np.round(freqs / 60)) <= 1.0)
    return float(spectrum[:, mains].sum() / spectrum[:, band].sum())


def features(x: np.ndarray, window: int = 200, step: int = 50) -> np.ndarray:
    """Log RMS per electrode of each window: (n_segments * n_windows, 64)."""
    starts = range(0, x.shape[1] - window + 1, step)
    rms = np.stack([np.sqrt((x[:, s : s + window] ** 2).mean(axis=1)) for s in starts], axis=1)
    return np.log(rms.reshape(-1, 64) + 1e-6)


def main(root: Path) -> None:
    t0 = time.perf_counter()
    sessions = {(k, split): read_session(root, 1, k, split)
                for k, split in ((1, "train"), (1, "test"), (2, "test"), (3, "train"), (3, "test"))}
    print("mains share of the 10-450 Hz power (within 1 Hz of 60 Hz harmonics):")
    for (k, split), s in sessions.items():
        print(f"  session {k} {split}: {100 * mains_share(s.emg):.2f} %")
    print("\nRMS + LDA window accuracy (rows: training session; columns: test session)")
    for notch in (None, 60.0):
        print(f"notch_hz = {notch}")
        for train_k in (1, 3):
            train = sessions[(train_k, "train")]
            filt = {"high_hz": 450.0, "notch_hz": notch, "crop_samples": 250}
            xt = bandpass(train.emg[:, None], FS, **filt)
            mean, std = fit_zscore(xt)
            xt = apply_zscore(xt, mean, std)[:, 0]
            n_win = features(xt[:1]).shape[0]
            lda = LinearDiscriminantAnalysis(solver="lsqr", shrinkage=0.1)
            lda.fit(features(xt), np.repeat(train.gesture, n_win))
            row = []
            for test_k in (1, 2, 3):
                test = sessions[(test_k, "test")]
                xs = apply_zscore(bandpass(test.emg[:, None], FS, **filt), mean, std)[:, 0]
                row.append(lda.score(features(xs), np.repeat(test.gesture, n_win)))
            print(f"  train {train_k}: " + "  ".join(f"test {k}: {a:.3f}" for k, a in zip((1, 2, 3), row, strict=True)))
    print(f"\n{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[2] / "shared/real/flexemg")
