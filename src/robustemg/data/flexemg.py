"""Reader of the FlexEMG recordings (Moin et al., ISCAS 2018): a monopolar 16 x 4 array at 1 kHz.

Only used as real backgrounds for checks (the quality monitor's false alarms,
fault recall on real signal, interpolation quality); the files are GPL data
and stay outside the project, in ``<repo>/../shared/real/flexemg``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io

__all__ = ["FLEXEMG_FS", "default_flexemg_folder", "read_flexemg_trials"]

FLEXEMG_FS = 1000.0
_LSB_MV = 0.00305176


def default_flexemg_folder() -> Path:
    """``<repo>/../shared/real/flexemg`` (exists only where the shared folder is beside the clone)."""
    from ..config import REPO_ROOT

    return REPO_ROOT.parent / "shared" / "real" / "flexemg"


def read_flexemg_trials(folder: str | Path | None = None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """All trials of the folder as one array on the 16 x 4 array layout.

    Parameters
    ----------
    folder : path-like, optional
        The FlexEMG folder (with ``arraymap.mat`` and ``data/*/*.mat``);
        default :func:`default_flexemg_folder`.

    Returns
    -------
    emg : ndarray of float64, shape (n_trials, 1, 28000, 16, 4)
        mV (``raw * lsbmV``), one grid; element ``[..., r, c]`` is the
        electrode at row r, column c of ``arraymap``.
    movement : ndarray of bool, shape (n_trials, 28000)
        Samples inside the four 5 s gestures of each trial.
    names : list of str
        The trial files.

    Raises
    ------
    FileNotFoundError
        Naming the folder when ``arraymap.mat`` or the trials are missing.
    """
    folder = Path(folder) if folder is not None else default_flexemg_folder()
    amap_path = folder / "arraymap.mat"
    files = sorted((folder / "data").glob("*/*.mat"))
    if not amap_path.is_file() or not files:
        raise FileNotFoundError(f"{folder}: expected arraymap.mat and data/*/*.mat (the FlexEMG recordings)")
    arraymap = scipy.io.loadmat(amap_path)["arraymap"].astype(int) - 1  # 0-based channel numbers
    trials, moving = [], []
    for path in files:
        mat = scipy.io.loadmat(path)
        raw = mat["raw"].astype(np.float64)
        p = mat["p"]
        lsb = float(np.squeeze(p["lsbmV"][0, 0])) if "lsbmV" in p.dtype.names else _LSB_MV
        rest = int(np.squeeze(p["timerest"][0, 0]))
        gest = int(np.squeeze(p["timegest"][0, 0]))
        trials.append(raw[:, arraymap] * lsb)  # (T, 16, 4)
        m = np.zeros(raw.shape[0], dtype=bool)
        m[rest : rest + 4 * gest] = True
        moving.append(m)
    return np.stack(trials)[:, None], np.stack(moving), [f.name for f in files]
