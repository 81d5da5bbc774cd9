"""Sliding windows: the one place that turns seconds into samples and counts windows."""

from __future__ import annotations

import numpy as np

__all__ = ["seconds_to_samples", "window_params", "n_windows", "window_starts"]


def seconds_to_samples(duration_s: float, fs: float) -> int:
    """``round(duration_s * fs)`` as an int, rounding half away from zero.

    Python's ``round`` rounds half to even; a duration that lands exactly on
    half a sample is rare but the rule should not depend on parity.
    """
    if duration_s < 0:
        raise ValueError(f"duration_s must be >= 0, got {duration_s}")
    return int(np.floor(duration_s * fs + 0.5))


def window_params(fs: float, window_s: float = 0.2, step_s: float = 0.01) -> tuple[int, int]:
    """Window and step lengths in samples: 410 and 20 at 2048 Hz for the paper's 200 ms / 10 ms."""
    window_samples = seconds_to_samples(window_s, fs)
    step_samples = seconds_to_samples(step_s, fs)
    if window_samples < 1 or step_samples < 1:
        raise ValueError(
            f"window_s={window_s}, step_s={step_s} at fs={fs} Hz give "
            f"{window_samples} and {step_samples} samples; both must be >= 1"
        )
    return window_samples, step_samples


def n_windows(n_samples: int, window_samples: int, step_samples: int) -> int:
    """Number of windows that fit in a segment without crossing its end.

    Raises
    ------
    ValueError
        If the segment is shorter than one window or a length is not positive.
    """
    if window_samples < 1 or step_samples < 1:
        raise ValueError(
            f"window_samples and step_samples must be >= 1, got {window_samples}, {step_samples}"
        )
    if n_samples < window_samples:
        raise ValueError(
            f"a segment of {n_samples} samples holds no window of {window_samples} samples"
        )
    return 1 + (n_samples - window_samples) // step_samples


def window_starts(n_samples: int, window_samples: int, step_samples: int) -> np.ndarray:
    """First sample of each window, shape ``(n_windows,)``."""
    return np.arange(n_windows(n_samples, window_samples, step_samples)) * step_samples
