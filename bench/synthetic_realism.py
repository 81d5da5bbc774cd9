"""The synthetic subject beside a real HD-sEMG array: one table of the same statistics.

Columns: the real FlexEMG array (monopolar, 16 x 4 at 1 kHz, subject 1's 10
test trials, the channels with contact problems left out), the simulator's
contacts (monopolar) and the simulator's file (single-differential, as the
database records). The simulator's subject goes through the real path: it is
written as a monopolar subject file, loaded with the loader, and
differentiated with :func:`robustemg.data.derivation.differentiate`, which is
exactly what the differential file holds (tests/test_synthetic.py).

Rows:

* neighbour correlation (band-passed 20-450 Hz, median over electrode pairs
  and segments) one and two electrodes apart along and across the fibres.
  The simulator's rows run along the fibres; the real array's pitch and
  orientation are not documented: its 4-electrode axis is compared with
  the simulator's rows (along the fibres) and its 16-electrode axis (which
  wraps around the forearm) with the columns. The real array itself says
  which axis is smoother: the 4-electrode one, as a field that spreads
  further along the fibres gives;
* spectral peak, median frequency and share of power in 20-450 Hz of the raw
  signals (movement periods; the real array at 1 kHz, the simulator at its
  own rate);
* RMS (mV) of the band-passed signals during movement and rest;
* excess kurtosis of the band-passed movement signals;
* accuracy of an LDA on per-channel RMS of 200 ms windows (step 10 ms), and
  the same LDA with 10% / 25% of the electrodes zeroed at test time (10
  random masks each, the same electrodes on both grids). The simulator
  trains on repetitions 1, 3, 4 and tests on 2, 5 of the 1.2 s transient
  segments at its gesture count (65 by default); the real array has only
  4 gestures: it trains on the odd trials and tests on the even ones, whole
  5 s gesture periods. The accuracies are therefore not comparable between
  the columns, only the drops under dropout within each.

Usage::

    PYTHONPATH=src .venv/bin/python bench/synthetic_realism.py [--seed 0] [--settings full|demo]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.signal
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis

from robustemg.core.paths import repo_root
from robustemg.data import Segments, load_subject, open_subject
from robustemg.data.derivation import differentiate
from robustemg.data.windows import window_params, window_starts
from robustemg.simulation.realism import (
    FLEXEMG_FS,
    contact_problems,
    flexemg_folder,
    kurtosis,
    neighbour_correlations,
    read_flexemg,
    spectrum_figures,
)
from robustemg.simulation.synthetic import (
    monopolar_contacts,
    recording_settings,
    write_subject_file,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test oracles
from reference import prepare_subject  # noqa: E402

SETTINGS = {
    "full": {},  # the simulator's defaults: 65 gestures x 5 repetitions at 2048 Hz
    "demo": {"n_gestures": 8, "fs": 1024.0, "movement_s": 3.0, "rest_s": 2.0},
}
STATS_DURATION_S = 2.5  # movement stretch for the correlations, spectra and kurtosis
N_STATS_SEGMENTS = 40  # at most this many segments (evenly spread) for those statistics


def window_rms(x: np.ndarray, fs: float) -> np.ndarray:
    """Per-channel RMS of every 200 ms window (10 ms step).

    Parameters
    ----------
    x : ndarray, shape (n_segments, n_samples, n_channels)

    Returns
    -------
    ndarray, shape (n_segments, n_windows, n_channels)
    """
    window, step = window_params(fs)
    power = np.zeros((x.shape[0], x.shape[1] + 1, x.shape[2]))
    np.cumsum(np.square(x, dtype=np.float64), axis=1, out=power[:, 1:])
    starts = window_starts(x.shape[1], window, step)
    return np.sqrt((power[:, starts + window] - power[:, starts]) / window)


def lda_with_dropout(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_test: np.ndarray,
    y_test: np.ndarray,
    n_electrodes: int,
    rng: np.random.Generator,
) -> dict[str, float]:
    """LDA accuracy clean and with 10% / 25% of the electrodes zeroed (10 masks each).

    Features are ``(n, n_tiles * n_electrodes)``: the same electrodes are
    zeroed in every tile (grid).
    """
    lda = LinearDiscriminantAnalysis().fit(x_train, y_train)
    scores = {"lda 0%": lda.score(x_test, y_test)}
    tiles = x_train.shape[1] // n_electrodes
    for rate in (0.1, 0.25):
        accs = []
        for _ in range(10):
            keep = np.ones(n_electrodes, dtype=bool)
            keep[rng.choice(n_electrodes, round(rate * n_electrodes), replace=False)] = False
            accs.append(lda.score(x_test * np.tile(keep, tiles), y_test))
        scores[f"lda {round(100 * rate)}%"] = float(np.mean(accs))
    return scores


def segment_features(seg: Segments) -> tuple[np.ndarray, np.ndarray]:
    """Window RMS features of prepared segments, (n_windows_total, n_grids*64), and labels."""
    x = seg.emg.transpose(0, 2, 1, 3, 4).reshape(
        seg.n_segments, seg.n_samples, -1
    )  # (n, g, t, 8, 8) -> (n, t, g*64)
    rms = window_rms(x, seg.fs)
    return rms.reshape(-1, rms.shape[2]), np.repeat(seg.gesture, rms.shape[1])


def field_stats(move: np.ndarray, rest: np.ndarray, fs: float, valid=None) -> dict[str, float]:
    """Spatial, spectral and amplitude rows of one column.

    ``move``: (n_segments, n_samples, n_rows, n_cols) movement stretches (for
    the 8 x 8 grids, one segment per grid); ``rest``: the same layout at rest.
    """
    corr = neighbour_correlations(move, fs, valid=valid)
    cols = np.ones(move.shape[2:], bool) if valid is None else valid
    sel = move[:, :, cols]  # (n, t, n_valid)
    sos = scipy.signal.butter(4, (20, 450), btype="band", fs=fs, output="sos")
    move_bp = scipy.signal.sosfiltfilt(sos, sel, axis=1)
    rest_bp = scipy.signal.sosfiltfilt(sos, rest[:, :, cols], axis=1)
    spec = spectrum_figures(sel, fs, axis=1)
    return {
        "corr along fibres, 1 apart": corr[(1, 0)],
        "corr along fibres, 2 apart": corr[(2, 0)],
        "corr across fibres, 1 apart": corr[(0, 1)],
        "corr across fibres, 2 apart": corr[(0, 2)],
        "spectral peak (Hz)": spec["peak_hz"],
        "median frequency (Hz)": spec["median_hz"],
        "power in 20-450 Hz (%)": 100 * spec["band_share"],
        "RMS movement (mV)": float(np.median(np.sqrt(np.mean(move_bp**2, axis=1)))),
        "RMS rest (mV)": float(np.median(np.sqrt(np.mean(rest_bp**2, axis=1)))),
        "kurtosis (excess)": kurtosis(sel, fs, axis=1),
    }


def real_column(folder: Path, rng: np.random.Generator) -> tuple[dict[str, float], dict]:
    array = read_flexemg(folder)
    problems = contact_problems(array.raw, FLEXEMG_FS)
    valid = ~np.isin(array.arraymap, list(problems))
    move, labels = array.gesture_periods()  # (trials*4, 5000, 16, 4)
    rest = array.rest_period()
    # The real array's 4-electrode axis is compared with the simulator's rows
    # (along the fibres): transpose to (n, t, 4, 16).
    stats = field_stats(move.transpose(0, 1, 3, 2), rest.transpose(0, 1, 3, 2), FLEXEMG_FS, valid.T)
    sos = scipy.signal.butter(4, (20, 450), btype="band", fs=FLEXEMG_FS, output="sos")
    bp = scipy.signal.sosfiltfilt(sos, move[:, :, valid], axis=1)  # (n, t, n_valid)
    feats = window_rms(bp, FLEXEMG_FS)
    trial = np.repeat(np.arange(array.raw.shape[0]), array.sequence.shape[1])
    train = trial % 2 == 0  # trials 1, 3, 5, ... (0-based even)
    n_win = feats.shape[1]
    stats.update(
        lda_with_dropout(
            feats[train].reshape(-1, feats.shape[2]),
            np.repeat(labels[train], n_win),
            feats[~train].reshape(-1, feats.shape[2]),
            np.repeat(labels[~train], n_win),
            int(valid.sum()),
            rng,
        )
    )
    return stats, problems


def simulated_columns(
    seed: int, kwargs: dict, folder: str, rng: np.random.Generator
) -> tuple[dict, dict, dict]:
    timings = {}
    with tempfile.TemporaryDirectory(prefix="robustemg-realism-", dir=folder) as tmp:
        t0 = time.perf_counter()
        path = write_subject_file(Path(tmp) / "s1.mat", seed, recording="monopolar", **kwargs)
        timings["simulate+write"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with open_subject(path, duration_s=STATS_DURATION_S) as reader:
            n = reader.table.n_segments
            pick = np.unique(np.linspace(0, n - 1, min(n, N_STATS_SEGMENTS)).round().astype(int))
            contacts = reader.read(pick)  # (n, 2, t, 8, 8) monopolar
            fs = reader.table.fs
        settings = recording_settings(seed, **kwargs)
        rest_n = round(settings["rest_s"] * settings["fs"])  # the lead-in rest
        rest_contacts = monopolar_contacts(seed, 0, rest_n, recording="monopolar", **kwargs)[None]
        stats = {}
        for name, move, rest in (
            ("monopolar", contacts, rest_contacts),
            ("differential", differentiate(contacts), differentiate(rest_contacts)),
        ):
            # One 8 x 8 field per grid and segment: (n, g, t, 8, 8) -> (n*g, t, 8, 8).
            stats[name] = field_stats(
                move.reshape(-1, *move.shape[2:]), rest.reshape(-1, *rest.shape[2:]), fs
            )
        del contacts
        timings["statistics"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a complete subject: nothing to report
            seg = load_subject(path, context_s=0.1)
        for name in ("monopolar", "differential"):
            if name == "differential":
                seg = dataclasses.replace(seg, emg=differentiate(seg.emg))
            prepared = prepare_subject(seg)
            x_train, y_train = segment_features(prepared.train)
            x_test, y_test = segment_features(prepared.test)
            del prepared
            stats[name].update(lda_with_dropout(x_train, y_train, x_test, y_test, 64, rng))
        timings["LDA"] = time.perf_counter() - t0
    return stats["monopolar"], stats["differential"], timings


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seed", type=int, default=0, help="synthetic subject seed")
    parser.add_argument("--settings", choices=sorted(SETTINGS), default="full")
    parser.add_argument("--folder", default=None, help="where the temporary subject file goes")
    parser.add_argument(
        "--real", default=None, help="FlexEMG folder (default: <repo>/../shared/real/flexemg)"
    )
    args = parser.parse_args(argv)
    kwargs = SETTINGS[args.settings]
    real_folder = Path(args.real) if args.real else flexemg_folder(repo_root())
    t_start, cpu_start = time.perf_counter(), time.process_time()
    columns, headers = [], []
    if real_folder.is_dir():
        real, problems = real_column(real_folder, np.random.default_rng(args.seed))
        columns.append(real)
        headers.append("real (FlexEMG, monopolar)")
        print("real array: channels left out (contact problems):")
        for ch, why in problems.items():
            print(f"  channel {ch + 1}: {why}")
    else:
        print(f"{real_folder} not found: the real column is left out")
    mono, diff, timings = simulated_columns(
        args.seed, kwargs, args.folder or tempfile.gettempdir(), np.random.default_rng(args.seed)
    )
    columns += [mono, diff]
    headers += [f"sim seed {args.seed}, monopolar", "sim, differential"]
    print(
        f"simulator settings {args.settings}: "
        f"{kwargs or 'defaults (65 gestures x 5 repetitions, 2048 Hz)'}; "
        + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items())
    )
    width = max(len(k) for k in columns[-1])
    print(f"{'':{width}}  " + "  ".join(f"{h:>26}" for h in headers))
    for key in columns[-1]:
        values = []
        for col in columns:
            v = col.get(key, float("nan"))
            values.append(f"{100 * v:26.1f}" if key.startswith("lda") else f"{v:26.3g}")
        label = f"{key} (%)" if key.startswith("lda") else key
        print(f"{label:{width}}  " + "  ".join(values))
    print(
        f"total {time.perf_counter() - t_start:.0f} s wall, "
        f"{time.process_time() - cpu_start:.0f} s CPU (this process)"
    )


if __name__ == "__main__":
    main()
