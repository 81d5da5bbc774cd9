"""StreamingDecoder: cached trunk equals forward on its windows; causal preprocessing oracle."""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import pytest
import scipy.signal
import torch
from torch import nn

from model_helpers import randomise_
from robustemg.models import CNN3D, CapsNet3D, fast_paths
from robustemg.realtime import StreamingDecoder
from robustemg.realtime.compiler import Affine

SMALL = dict(n_grids=2, n_times=205, n_outputs=12, width=0.25, time_scale=0.5)
FS = 1024.0


@functools.cache
def small_model(name: str, **overrides) -> nn.Module:
    cls = {"cnn3d": CNN3D, "capsnet3d": CapsNet3D}[name]
    return randomise_(cls(**{**SMALL, **overrides}, seed=0), seed=1).eval()


@functools.cache
def paper_model(name: str) -> nn.Module:
    cls = {"cnn3d": CNN3D, "capsnet3d": CapsNet3D}[name]
    return randomise_(cls(seed=0), seed=1).eval()


def stats(n_grids: int = 2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    mean = 0.2 * rng.standard_normal((n_grids, 8, 8))
    std = 0.5 + rng.random((n_grids, 8, 8))
    return mean.astype(np.float32), std.astype(np.float32)


def raw_stream(n_samples: int, seed: int = 0, n_grids: int = 2) -> np.ndarray:
    """Raw-like signal (n_grids, n_samples, 8, 8): noise, a DC offset and a 50 Hz hum."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_samples) / FS
    hum = 3.0 * np.sin(2 * np.pi * 50 * t)[None, :, None, None]
    return 2.0 * rng.standard_normal((n_grids, n_samples, 8, 8)) + 5.0 + hum


def decoder(model, step_samples, **kwargs) -> StreamingDecoder:
    mean, std = stats(model.n_grids)
    return StreamingDecoder(
        model,
        fs=FS,
        mean=mean,
        std=std,
        window_samples=model.n_times,
        step_samples=step_samples,
        **kwargs,
    )


def stream_and_compare(dec, model, signal, step_samples, atol=1e-5):
    """Push ``signal`` chunk by chunk; every score must equal ``forward`` on ``dec.window()``.

    The reference runs through the model's own PyTorch modules (fast paths off).
    """
    n_none, compared, scores = 0, 0, []
    for start in range(0, signal.shape[1] - step_samples + 1, step_samples):
        out = dec.push(signal[:, start : start + step_samples])
        if out is None:
            n_none += 1
            continue
        with torch.no_grad(), fast_paths(enabled=False):
            expected = model(torch.from_numpy(dec.window())[None])[0].numpy()
        assert out.shape == (model.n_outputs,) and out.dtype == np.float32
        np.testing.assert_allclose(out, expected, rtol=0, atol=atol)
        scores.append(out)
        compared += 1
    return n_none, compared, np.array(scores)


@pytest.mark.parametrize(
    "name, step_samples, use_fft",
    [
        ("cnn3d", 10, None),  # FFT for the 50-tap kernels
        ("cnn3d", 10, False),  # GEMM everywhere
        ("cnn3d", 7, None),  # the window (205) is not a multiple of the step
        ("cnn3d", 250, None),  # chunks longer than a window
        ("cnn3d-bn", 10, None),  # batch norm between conv and ReLU: an affine map in eval
        ("capsnet3d", 10, None),
        ("capsnet3d", 4, None),
        ("capsnet3d", 26, None),  # more than the 15 new positions the last layers need
    ],
)
def test_scores_equal_forward_on_the_decoders_windows(name, step_samples, use_fft):
    model = small_model("cnn3d", batch_norm=True) if name == "cnn3d-bn" else small_model(name)
    dec = decoder(model, step_samples, use_fft=use_fft)
    n_none, compared, scores = stream_and_compare(
        dec, model, raw_stream(205 + 8 * step_samples), step_samples
    )
    assert n_none == math.ceil(205 / step_samples) - 1  # None until the first window is full
    assert compared >= 8
    assert scores.std(axis=0).max() > 1e-3  # the windows differ: not a constant output


@pytest.mark.slow  # paper-size models
@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
def test_paper_size_a_few_steps(name):
    model = paper_model(name)
    mean, std = stats()
    dec = StreamingDecoder(
        model, fs=2048.0, mean=mean, std=std, window_samples=410, step_samples=20
    )
    signal = raw_stream(420 + 2 * 20, seed=3)
    n_none, compared, _ = stream_and_compare(dec, model, signal, 20)
    assert (n_none, compared) == (20, 3)


def test_causal_preprocessing_oracle():
    """Chunked preprocessing equals one sosfilt over the whole signal, z-score, abs, crop."""
    model = small_model("cnn3d")
    mean, std = stats()
    signal = raw_stream(300, seed=4)
    dec = decoder(model, 10, offset=(0, 2))
    chunks = [dec.preprocess(signal[:, i : i + 10]) for i in range(0, 300, 10)]
    got = np.concatenate(chunks, axis=1)  # (2, 300, 6, 6)

    sos = scipy.signal.butter(4, [10.0, 500.0], btype="band", fs=FS, output="sos")
    patch = signal[:, :, 0:6, 2:8]  # (2, 300, 6, 6) at offset (0, 2)
    # steady state for the first sample; zi is (sections, grid, 2, 6, 6) for axis=1
    zi = scipy.signal.sosfilt_zi(sos)[:, None, :, None, None] * patch[None, :, 0:1]
    filtered, _ = scipy.signal.sosfilt(sos, patch, axis=1, zi=zi)
    mean_p, std_p = mean[:, None, 0:6, 2:8], std[:, None, 0:6, 2:8]
    expected = np.abs((filtered - mean_p) / std_p)
    assert got.shape == expected.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    # A constant (DC) input does not ring: the filter starts in its steady state.
    dc = decoder(model, 10).preprocess(np.full((2, 40, 8, 8), 7.0))
    np.testing.assert_allclose(dc, np.abs(mean / std)[:, None, 1:7, 1:7].repeat(40, 1), atol=1e-5)


def test_window_is_the_last_preprocessed_samples_at_the_offset():
    model = small_model("capsnet3d")
    signal = raw_stream(250, seed=5)
    dec, shadow = decoder(model, 10, offset=(2, 0)), decoder(model, 10, offset=(2, 0))
    history = []
    for i in range(0, signal.shape[1], 10):
        dec.push(signal[:, i : i + 10])
        history.append(shadow.preprocess(signal[:, i : i + 10]))
    expected = np.concatenate(history, axis=1)[:, -205:]
    np.testing.assert_array_equal(dec.window(), expected)
    assert dec.n_received == 250


def test_reset_replays_identically_and_the_model_is_untouched():
    model = small_model("capsnet3d").train()
    try:
        dec = decoder(model, 10)
        signal = raw_stream(260, seed=6)
        first = [dec.push(signal[:, i : i + 10]) for i in range(0, 260, 10)]
        dec.reset()
        second = [dec.push(signal[:, i : i + 10]) for i in range(0, 260, 10)]
        assert model.training  # the decoder works on an eval copy
    finally:
        model.eval()
    for a, b in zip(first, second, strict=True):
        assert (a is None and b is None) or np.array_equal(a, b)
    with pytest.raises(ValueError, match="first window is full after 210"):
        dec.reset() or dec.window()


def test_bad_arguments_raise():
    cnn, caps = small_model("cnn3d"), small_model("capsnet3d")
    mean, std = stats()
    common = dict(fs=FS, mean=mean, std=std, window_samples=205)
    with pytest.raises(ValueError, match=r"step_samples=5.*multiple of 2"):
        StreamingDecoder(caps, **common, step_samples=5)
    with pytest.raises(ValueError, match=r"window_samples=204; expected the model's n_times=205"):
        StreamingDecoder(cnn, **{**common, "window_samples": 204}, step_samples=10)
    with pytest.raises(ValueError, match=r"std has 1 value\(s\) <= 0"):
        StreamingDecoder(
            cnn,
            **{**common, "std": np.where(np.arange(128).reshape(2, 8, 8) == 3, 0.0, std)},
            step_samples=10,
        )
    with pytest.raises(ValueError, match=r"mean has shape \(8, 8\); expected \(2, 8, 8\)"):
        StreamingDecoder(cnn, **{**common, "mean": mean[0]}, step_samples=10)
    with pytest.raises(ValueError, match="Nyquist"):
        StreamingDecoder(cnn, **{**common, "high_hz": 600.0}, step_samples=10)
    with pytest.raises(ValueError, match="offsets"):
        StreamingDecoder(cnn, **common, step_samples=10, offset=(3, 0))
    with pytest.raises(ValueError, match="WindowModel"):
        StreamingDecoder(nn.Linear(2, 2), **common, step_samples=10)
    dec = StreamingDecoder(cnn, **common, step_samples=10)
    with pytest.raises(
        ValueError, match=r"chunk has shape \(2, 9, 8, 8\); expected .*step_samples=10"
    ):
        dec.push(np.zeros((2, 9, 8, 8)))
    with pytest.raises(ValueError, match=r"chunk has shape \(3, 10, 8, 8\); expected \(n_grids=2"):
        dec.push(np.zeros((3, 10, 8, 8)))


def test_batch_norm_after_the_last_activation_of_the_trunk():
    # A batch norm after the ReLU of the last block has no convolution after it to fold
    # into: the decoder must still apply it (and fold the others). Extra batch norms in
    # every CNN3D block, before and after the ReLU, with random running statistics.
    model = CNN3D(**SMALL, batch_norm=True, seed=0)
    for block in model.features.children():
        block.append(nn.BatchNorm3d(block[0].out_channels))
    model = randomise_(model, seed=2).eval()
    dec = decoder(model, 10)
    # The last block's trailing batch norm is applied, not folded.
    assert any(isinstance(op, Affine) for op in dec._stages[-1].post)
    _, compared, _ = stream_and_compare(dec, model, raw_stream(205 + 40), 10)
    assert compared == 4


def test_unstreamable_trunk_raises():
    model = CNN3D(**SMALL, seed=0)
    model.features.block2.append(nn.MaxPool3d(1))  # not element-wise over time steps
    mean, std = stats()
    with pytest.raises(ValueError, match="MaxPool3d, which is not element-wise"):
        StreamingDecoder(model, fs=FS, mean=mean, std=std, window_samples=205, step_samples=10)


def test_replay_paces_chunks_and_scores_labelled_windows():
    """Fake clock: real-time pacing sleeps one period per chunk; decisions from forward."""
    from robustemg.data import Segments
    from robustemg.realtime import replay

    model = small_model("cnn3d")
    rng = np.random.default_rng(7)
    context, labelled = 30, 260
    emg = rng.standard_normal((2, 2, labelled + 2 * context, 8, 8)).astype(np.float32)
    segments = Segments(
        emg=emg,
        gesture=np.array([3, 5]),
        repetition=np.array([2, 5]),
        fs=FS,
        subject="t",
        context_samples=context,
    )
    now = [0.0]
    slept = []

    def sleep(seconds):
        slept.append(seconds)
        now[0] += seconds

    dec = decoder(model, 10)
    report = replay(dec, segments, speed=2.0, vote_steps=5, clock=lambda: now[0], sleep=sleep)
    n_chunks = (labelled + 2 * context) // 10
    assert len(slept) == 2 * n_chunks and report.late_steps == 0
    np.testing.assert_allclose(slept, 10 / FS / 2.0)  # half a chunk's duration each
    assert report.step_ms.shape == (2 * (n_chunks - 20),)  # 20 chunks before the first window

    # The same predictions from forward on each labelled window of the decoder's stream.
    shadow = decoder(model, 10)
    for index, row in report.segments.iterrows():
        shadow.reset()
        predictions = []
        for start in range(0, emg.shape[2], 10):
            out = shadow.push(emg[index, :, start : start + 10])
            end = start + 10
            if out is not None and end - 205 >= context and end <= context + labelled:
                predictions.append(int(np.argmax(out)))
        assert row["n_steps"] == len(predictions) == (labelled - 205) // 10 + 1
        assert row["decision"] == np.bincount(predictions[-5:]).argmax()
        assert row["step_accuracy"] == np.mean(np.equal(predictions, segments.gesture[index]))
        assert row["dropped_chunks"] == 0  # clean signal: no electrode dropped
    with pytest.raises(ValueError, match="speed=-1"):
        replay(dec, segments, speed=-1)
    # A NaN sample in one chunk of the second segment's stream is reported there.
    emg[1, 0, 100, 3, 3] = np.nan
    report = replay(dec, segments, speed=0)
    assert report.segments["dropped_chunks"].tolist() == [0, 1]


@pytest.mark.slow
def test_stream_command(tmp_path, capsys):
    """``python -m robustemg stream`` on the smoke grid's subject with an untrained model."""
    from robustemg import cli
    from robustemg.core.paths import repo_root
    from robustemg.experiment.config import load_run_config
    from robustemg.experiment.run import load_run_data, make_model
    from robustemg.models import save_model

    params = str(repo_root() / "params" / "smoke.yaml")
    folder = {"data.folder": str(tmp_path / "data")}  # the generated subject stays in tmp_path
    cfg = load_run_config(params, model="capsnet3d", augmentation="0", subject=1, overrides=folder)
    state = save_model(make_model(cfg, load_run_data(cfg)), tmp_path / "model.pt")  # names itself
    argv = ["stream", "--model-state", str(state), "--params", params, "--speed", "0",
            "--set", f"data.folder={folder['data.folder']}"]
    assert cli.main([*argv, "--segments", "2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("capsnet3d from") and "2 raw test segments" in out
    assert "latency per step (ms): p50" in out and "decisions (majority of the last 10" in out
    assert out.count("  segment ") == 2
    assert cli.main(["stream", "--model-state", str(tmp_path / "missing.pt")]) == cli.EXIT_USAGE


@pytest.mark.parametrize("n_fft", [8, 9, 120, 125])
def test_partial_irfft_matrix_equals_irfft(n_fft):
    # The FFT stages' inverse transform: a matrix over the spectrum's real and imaginary
    # planes whose rows are the first samples of torch.fft.irfft (oracle), including the
    # DC and Nyquist bins' imaginary parts, which irfft ignores.
    from robustemg.realtime.compiler import partial_irfft_matrix

    rng = np.random.default_rng(n_fft)
    bins = n_fft // 2 + 1
    spectrum = torch.from_numpy(
        rng.standard_normal((bins, 5)) + 1j * rng.standard_normal((bins, 5))
    )
    n = n_fft - 3
    expected = torch.fft.irfft(spectrum, n=n_fft, dim=0)[:n]  # (n, 5)
    planes = torch.view_as_real(spectrum).permute(0, 2, 1).reshape(2 * bins, 5)  # (bin, re/im)
    got = partial_irfft_matrix(n_fft, n) @ planes
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)


def test_ring_reads_only_the_positions_it_holds():
    from robustemg.realtime.ring import Ring

    ring = Ring(4, (1,), torch.float32)
    for start in range(0, 10, 3):  # positions 0..11 in writes of 3 (wrapping)
        ring.write(start, torch.arange(start, start + 3, dtype=torch.float32)[:, None])
    assert ring.read(8, 4)[:, 0].tolist() == [8.0, 9.0, 10.0, 11.0]  # contiguous across the wrap
    with pytest.raises(RuntimeError, match="holds 8..11"):
        ring.read(7, 2)  # overwritten
    with pytest.raises(RuntimeError, match="holds 8..11"):
        ring.read(10, 3)  # not written yet
    with pytest.raises(RuntimeError, match="holds 4"):
        ring.write(12, torch.zeros(5, 1))
    ring.clear()
    with pytest.raises(RuntimeError):
        ring.read(0, 1)


# ----------------------------------------------------------------------------- bad samples

OFFSET = (1, 1)  # the centre patch
BAD = (1, 2, 3)  # grid, patch row, patch col of the electrode the tests corrupt


def oracle_preprocess(signal, bad_chunks, step, start_late=False):
    """Causal preprocessing of ``signal`` with electrode BAD withheld in ``bad_chunks``.

    In a bad chunk the electrode's filter input holds its last good raw sample and its
    output is zero; with ``start_late`` the electrode's filter starts (at steady state)
    with its first good chunk, as if the stream began there.
    """
    mean, std = stats()
    sos = scipy.signal.butter(4, [10.0, 500.0], btype="band", fs=FS, output="sos")
    r, c = OFFSET
    patch = signal[:, :, r : r + 6, c : c + 6].astype(np.float64).copy()  # (G, n, 6, 6)
    g, i, j = BAD
    for k in sorted(bad_chunks):
        if k > 0:
            patch[g, k * step : (k + 1) * step, i, j] = patch[g, k * step - 1, i, j]
    out = np.empty_like(patch)
    for gg, ii, jj in np.ndindex(2, 6, 6):
        x = patch[gg, :, ii, jj]
        first = 0
        if start_late and (gg, ii, jj) == BAD:
            first = (max(bad_chunks) + 1) * step
        y = np.zeros_like(x)
        zi = scipy.signal.sosfilt_zi(sos) * x[first]
        y[first:], _ = scipy.signal.sosfilt(sos, x[first:], zi=zi)
        out[gg, :, ii, jj] = np.abs((y - mean[gg, r + ii, c + jj]) / std[gg, r + ii, c + jj])
    for k in bad_chunks:
        out[g, k * step : (k + 1) * step, i, j] = 0.0
    return out


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 1e300])
def test_bad_samples_drop_their_electrode_and_never_reach_the_filter(value):
    model = small_model("cnn3d")
    step = 10
    signal = raw_stream(205 + 15 * step, seed=8)
    bad_chunks = {21, 22, 25}  # after the first window (21 chunks) is full
    g, i, j = BAD
    corrupted = signal.copy()
    for k in bad_chunks:
        corrupted[g, k * step + 3, OFFSET[0] + i, OFFSET[1] + j] = value  # one sample per chunk
    corrupted[0, 5, 0, 0] = value  # outside the patch: never read
    dec = decoder(model, step)
    got, dropped = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow or invalid-value warnings either
        for k in range(signal.shape[1] // step):
            chunk = corrupted[:, k * step : (k + 1) * step]
            out = dec.push(chunk)
            if out is not None:
                assert np.isfinite(out).all()
                with torch.no_grad():
                    expected = model(torch.from_numpy(dec.window())[None])[0].numpy()
                np.testing.assert_allclose(out, expected, rtol=0, atol=1e-5)
            got.append(dec.window()[:, -step:] if out is not None else None)
            dropped.append(dec.dropped.copy())
    expected = oracle_preprocess(signal, bad_chunks, step)
    for k, frames in enumerate(got):
        if frames is not None:
            np.testing.assert_allclose(
                frames, expected[:, k * step : (k + 1) * step], rtol=1e-5, atol=1e-5
            )
    for k, flags in enumerate(dropped):
        want = np.zeros((2, 6, 6), bool)
        want[BAD] = k in bad_chunks
        np.testing.assert_array_equal(flags, want)
    assert dec.dropped_chunks[BAD] == len(bad_chunks) and dec.dropped_chunks.sum() == 3
    # The electrode is back after the bad chunks, and the other electrodes never moved.
    assert (np.asarray(got[-1])[BAD] > 0).any()
    dec.reset()
    assert not dec.dropped_chunks.any()


def test_an_electrode_bad_from_the_start_starts_its_filter_when_good():
    model = small_model("cnn3d")
    signal = raw_stream(300, seed=9)
    corrupted = signal.copy()
    g, i, j = BAD
    corrupted[g, 0:20, OFFSET[0] + i, OFFSET[1] + j] = np.nan  # the first two chunks
    dec = decoder(model, 10)
    got = np.concatenate(
        [dec.preprocess(corrupted[:, k : k + 10]) for k in range(0, 300, 10)], axis=1
    )
    expected = oracle_preprocess(signal, {0, 1}, 10, start_late=True)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert dec.dropped_chunks[BAD] == 2 and dec.dropped_chunks.sum() == 2


def test_non_real_chunks_and_bad_max_abs_z_are_refused():
    model = small_model("cnn3d")
    dec = decoder(model, 10)
    chunk = raw_stream(10)
    for bad in (chunk.astype(np.complex128), chunk > 0, chunk.astype(object), chunk.astype(str)):
        with pytest.raises(TypeError, match=f"chunk has dtype {bad.dtype}; expected real samples"):
            dec.push(bad)
        with pytest.raises(TypeError, match="expected real samples"):
            dec.preprocess(bad)
    assert dec.n_received == 0  # nothing was consumed
    dec.push(chunk.astype(np.int16))  # integer samples are real numbers
    for value in (0, -1.0, float("nan"), True, "1e6"):
        with pytest.raises(ValueError, match="max_abs_z"):
            decoder(model, 10, max_abs_z=value)
    broken = CNN3D(**SMALL, seed=0)
    with torch.no_grad():
        broken.features[0][0].weight[0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite values in features\.block1\.0\.weight"):
        decoder(broken, 10)


def test_max_abs_z_marks_out_of_range_values():
    model = small_model("cnn3d")
    signal = raw_stream(100, seed=10)
    spiky = signal.copy()
    spiky[0, 50, 3, 3] += 1e3  # about 1e3 raw units: a few hundred standard deviations
    lenient, strict = decoder(model, 10), decoder(model, 10, max_abs_z=50.0)
    for k in range(0, 100, 10):
        a, b = lenient.preprocess(spiky[:, k : k + 10]), strict.preprocess(spiky[:, k : k + 10])
    assert lenient.dropped_chunks.sum() == 0 and strict.dropped_chunks[0, 2, 2] == 1
    assert a.max() < 50 and b.max() < 50  # the spike has decayed by the last chunk
