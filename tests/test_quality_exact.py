"""The quality monitor's fast paths give the numbers of their plain NumPy references, bit for bit.

The streaming monitor's flags equal ``QualityMonitor.score``'s because both compute the same
floating-point operations in the same order; the fast paths (the streaming filters, the
neighbour interpolation's padded rows, the second neighbour pass beside the suspects only, the
running means' ring, the medians and means without NumPy's wrappers) keep that order. Each is
compared here with the plain code it replaced, on the layouts the monitor feeds it (time
innermost in memory, as the causal filters leave it, and C order), so a change that moves one
addition fails here before it shows as a flag that differs once in a thousand windows.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

import robustemg.faults.quality as quality
import robustemg.realtime.quality_stream as quality_stream
from robustemg.faults.quality import QualityMonitor, live_neighbour_mean


def windows(rng, shape=(2, 3, 2, 8, 8, 51), dtype=np.float64, scale=1.0):
    """Random (S, N, G, W, R, C) windows with time innermost in memory (a filtered segment's
    layout), of magnitudes spread over decades so that roundings differ between summation orders."""
    s, n, g, w, r, c = shape
    x = rng.standard_normal((s, g, r, c, n, w)) * scale * 10.0 ** rng.integers(-3, 3, (s, g, r, c, 1, 1))
    return np.transpose(x, (0, 4, 1, 5, 2, 3)).astype(dtype)  # (S, N, G, W, R, C) view


def bits_equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def reference_live_neighbour_mean(x, live):
    """The shifted-slice sums (above, below, left, right) the padded rows replaced."""
    shape = np.broadcast_shapes(np.shape(live), np.shape(x))
    live = np.asarray(live, dtype=bool)
    live = live.reshape((1,) * (len(shape) - live.ndim) + live.shape)
    xl = np.where(live, x, 0.0)
    total = np.zeros(xl.shape, dtype=np.result_type(xl.dtype, np.float32))
    count = np.zeros(live.shape, dtype=np.int64)
    for axis in (-2, -1):
        for shift in (1, -1):
            src = [slice(None)] * xl.ndim
            dst = [slice(None)] * xl.ndim
            if shift == 1:
                src[axis], dst[axis] = slice(0, -1), slice(1, None)
            else:
                src[axis], dst[axis] = slice(1, None), slice(0, -1)
            total[tuple(dst)] += xl[tuple(src)]
            count[tuple(dst)] += live[tuple(src)]
    mean = (total / np.maximum(count, 1)).astype(total.dtype, copy=False)  # in float64, rounded
    return mean, np.broadcast_to(count, shape)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("layout", ["time innermost", "C order"])
def test_live_neighbour_mean_equals_the_shifted_slice_sums(dtype, layout):
    rng = np.random.default_rng(0)
    for trial in range(20):
        x = windows(rng, (1, 2, 2, 17, int(rng.integers(1, 9)), int(rng.integers(1, 9))), dtype)
        if layout == "C order":
            x = np.ascontiguousarray(x)
        live = rng.random((*x.shape[:3], 1, *x.shape[4:])) > rng.uniform(0, 0.7)
        got, got_count = live_neighbour_mean(x, live)
        want, want_count = reference_live_neighbour_mean(x, live)
        assert bits_equal(got, want) and bits_equal(got_count, want_count), trial
        # The interpolation's RMS over time (its time order of addition) too.
        rms = lambda a: np.sqrt(np.mean(a**2, axis=3))  # noqa: E731
        assert bits_equal(rms(got), rms(want)), trial


def reference_neighbour_scores(band, live):
    """QualityMonitor._neighbour_scores as it was: the whole window, four directions each."""
    interp, count = reference_live_neighbour_mean(band, live[:, :, :, None])
    rms = lambda a: np.sqrt(np.mean(a**2, axis=3))  # noqa: E731
    level = rms(interp)
    disagree = np.where(count[:, :, :, 0] > 0, rms(band - interp) / (level + 1e-12), np.nan)
    own = rms(band) + 1e-12
    nearest = np.full(own.shape, np.inf)
    for axis in (-2, -1):
        for shift in (1, -1):
            dst = [slice(None)] * band.ndim
            src = [slice(None)] * band.ndim
            dst[axis], src[axis] = (slice(1, None), slice(0, -1)) if shift == 1 else (slice(0, -1), slice(1, None))
            here = tuple(dst[:3] + dst[4:])
            nearest[here] = np.minimum(nearest[here], rms(band[tuple(dst)] - band[tuple(src)]) / own[here])
    return disagree, nearest, level


def test_neighbour_scores_equal_the_whole_window_reference():
    monitor = QualityMonitor(2048.0)
    rng = np.random.default_rng(1)
    for trial in range(10):
        band = windows(rng, (2, 2, 2, 102, 8, 8), np.float32)
        live = rng.random((2, 2, 2, 8, 8)) > rng.uniform(0, 0.5)
        for got, want in zip(monitor._neighbour_scores(band, live), reference_neighbour_scores(band, live),
                             strict=True):
            assert bits_equal(got, want), trial


def test_the_second_neighbour_pass_beside_the_suspects_equals_the_whole_pass():
    """Including a single channel to redo (summed over two columns, not one contiguous one) and
    grids of one row or column."""
    monitor = QualityMonitor(2048.0)
    rng = np.random.default_rng(2)
    singles = 0
    for trial in range(200):
        rows, cols = int(rng.integers(1, 9)), int(rng.integers(1, 9))
        band = windows(rng, (int(rng.integers(1, 3)), int(rng.integers(1, 3)), 2, int(rng.integers(2, 110)),
                             rows, cols), np.float32)
        live = rng.random((*band.shape[:3], rows, cols)) > rng.uniform(0, 0.5)
        if trial % 4 == 0:  # one suspect in one corner: few channels to redo
            changed = np.zeros_like(live)
            changed[(0,) * 3 + (0, 0)] = live[(0,) * 3 + (0, 0)]
        else:
            changed = live & (rng.random(live.shape) < rng.uniform(0, 0.3))
        live2 = live & ~changed
        band_c = np.ascontiguousarray(band)
        first, _, _ = monitor._neighbour_scores(band, live, closest=False)
        want, _, _ = reference_neighbour_scores(band, live2)
        got = quality._redo_disagreement(band_c, live2, changed, first)
        assert bits_equal(got, want), trial
        singles += int(quality._beside(changed).sum() == 1)
    assert singles > 5  # the two-column case ran


def test_means_and_variances_without_numpy_wrappers_equal_numpy():
    rng = np.random.default_rng(3)
    for dtype in (np.float32, np.float64):
        for x in (windows(rng, dtype=dtype), np.ascontiguousarray(windows(rng, dtype=dtype))):
            assert bits_equal(quality._mean(x, 3), np.mean(x, axis=3))
            assert bits_equal(quality._mean(x, 3, keepdims=True), np.mean(x, axis=3, keepdims=True))
            assert bits_equal(quality._var(x, 3), np.var(x, axis=3))


def test_grid_medians_equal_numpy():
    rng = np.random.default_rng(4)
    a = rng.standard_normal((5, 2, 8, 8))
    a[0, 0, :3] = np.nan  # some NaN
    a[1, 1] = np.nan  # a grid of NaN only
    a[2, 0, 0, 0] = np.inf
    a[3] = np.round(a[3])  # ties
    assert bits_equal(quality._grid_median_plain(a[2:]), np.median(a[2:], axis=(-2, -1), keepdims=True))
    assert bits_equal(quality._grid_median_plain(a), np.median(a, axis=(-2, -1), keepdims=True))  # NaN: NaN
    with pytest.warns(RuntimeWarning):  # nanmedian's all-NaN warning; the fast one has none
        want = np.nanmedian(a, axis=(-2, -1), keepdims=True)
    assert bits_equal(quality._grid_nanmedian(a), want)
    odd = rng.standard_normal((3, 7, 5))
    odd[0, 2, 1] = np.nan
    assert bits_equal(quality._grid_median_plain(odd[1:]), np.median(odd[1:], axis=(-2, -1), keepdims=True))
    assert bits_equal(quality._grid_nanmedian(odd), np.nanmedian(odd, axis=(-2, -1), keepdims=True))


def test_longest_run_equals_a_loop():
    rng = np.random.default_rng(5)
    for p in (0.02, 0.3, 0.9):  # runs of 1 only (the fast path), and longer ones
        a = rng.random((3, 2, 40, 4, 5)) < p
        want = np.zeros((3, 2, 4, 5), dtype=np.int64)
        for idx in np.ndindex(want.shape):
            run = 0
            for v in a[idx[0], idx[1], :, idx[2], idx[3]]:
                run = run + 1 if v else 0
                want[idx] = max(want[idx], run)
        assert bits_equal(quality._longest_run(a, axis=2), want), p


def test_running_means_one_window_at_a_time_equal_the_whole_segment():
    """The ring of a stream's one-window calls against the cumulative sums of one call, and calls
    of several windows mixed in."""
    rng = np.random.default_rng(6)
    for span in (1, 3, 100):
        a = rng.standard_normal((1, 160, 2, 3, 9)) * 10.0 ** rng.integers(-3, 3, (1, 1, 2, 3, 9))
        whole = quality._Trail(span)("k", a)
        for pattern in ([1] * 160, [7, 1, 1, 30, 1, 120]):
            trail, got, at = quality._Trail(span), [], 0
            for n in pattern:
                got.append(trail("k", a[:, at : at + n]))
                trail.advance(n)
                at += n
            assert bits_equal(np.concatenate(got, axis=1), whole), (span, pattern)


def test_the_stream_filters_equal_sosfilt_and_the_fallback_the_kernel(monkeypatch):
    monitor = QualityMonitor(2048.0)
    rng = np.random.default_rng(7)
    x = rng.standard_normal((128, 45))
    for sos in (monitor._band, monitor._low, monitor._clean):
        zi = rng.standard_normal((128, sos.shape[0], 2))
        want, want_zf = scipy.signal.sosfilt(sos, x, axis=-1, zi=np.moveaxis(zi, 1, 0))
        got, got_zi = x.copy(), zi.copy()
        quality_stream._sosfilt_inplace(np.ascontiguousarray(sos), got, got_zi)
        assert bits_equal(got, want) and bits_equal(got_zi, np.moveaxis(want_zf, 0, 1))
        monkeypatch.setattr(quality_stream, "_sosfilt_kernel", None)
        fallback, fallback_zi = x.copy(), zi.copy()
        quality_stream._sosfilt_inplace(np.ascontiguousarray(sos), fallback, fallback_zi)
        monkeypatch.undo()
        assert bits_equal(fallback, want) and bits_equal(fallback_zi, got_zi)
