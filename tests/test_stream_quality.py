"""The quality monitor in the streaming decoder: flags equal ``score``'s, masked path exact, NaN, errors."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import scipy.signal
import torch

from model_helpers import randomise_
from robustemg.core.validation import ValidationError
from robustemg.faults.injection import CONTACT_FAULTS, inject_fault
from robustemg.faults.mitigation import mitigate
from robustemg.faults.quality import CRITERIA, QualityMonitor, QualityThresholds
from robustemg.models import CNN3D, fast_paths
from robustemg.realtime import StreamingDecoder, StreamingQuality
from robustemg.realtime.preprocessor import CausalPreprocessor
from test_quality import _array_with_bad_contacts

FS = 1024.0
SMALL = dict(n_grids=2, n_times=205, n_outputs=12, width=0.25, time_scale=0.5)


def emg_like(n_seg: int, n_samples: int, seed: int, n_grids: int = 2, fs: float = FS) -> np.ndarray:
    """(n_seg, n_grids, n_samples, 8, 8) mV: a source shared by each grid plus each contact's own,
    band-limited, with a DC offset per contact (what a monitor fits on and a decoder reads)."""
    rng = np.random.default_rng(seed)
    sos = scipy.signal.butter(4, [30, 300], btype="band", fs=fs, output="sos")
    common = scipy.signal.sosfilt(sos, rng.standard_normal((n_seg, n_grids, n_samples, 1, 1)), axis=2)
    own = scipy.signal.sosfilt(sos, rng.standard_normal((n_seg, n_grids, n_samples, 8, 8)), axis=2)
    offset = rng.uniform(-0.5, 0.5, (1, n_grids, 1, 8, 8))
    return 0.05 * (common + 0.4 * own) + offset


def stream_monitor(sq: StreamingQuality, emg: np.ndarray, step: int) -> np.ndarray:
    """Push one recording (G, T, R, C) in chunks of ``step``; the per-sample mask (T, G, R, C)."""
    return np.concatenate([sq.push(emg[:, a : a + step]) for a in range(0, emg.shape[1], step)])


@functools.cache
def monitor_1024() -> QualityMonitor:
    return QualityMonitor(FS).fit(emg_like(3, 2048, seed=0))


@functools.cache
def small_cnn() -> CNN3D:
    return randomise_(CNN3D(**SMALL, seed=0), seed=1).eval()


def stats() -> tuple[np.ndarray, np.ndarray]:
    x = emg_like(1, 2048, seed=0)[0]
    return x.mean(axis=1), x.std(axis=1) * 3  # z-scores of a few units: the causal band-pass keeps EMG


def make_decoder(quality=None, step=16, **kwargs) -> StreamingDecoder:
    mean, std = stats()
    return StreamingDecoder(small_cnn(), fs=FS, mean=mean, std=std, window_samples=205, step_samples=step,
                            quality=quality, **kwargs)


def with_fault(emg: np.ndarray, fault: str, mask: np.ndarray, onset: int, fs: float = FS, seed: int = 1) -> np.ndarray:
    """``emg`` (S, G, T, R, C) with ``fault`` on ``mask``'s electrodes from sample ``onset`` on."""
    faulted = inject_fault(emg, fault, mask, fs=fs, seed=seed).emg
    out = emg.copy()
    out[:, :, onset:] = faulted[:, :, onset:]
    return out


# -- the streaming monitor equals the offline one


@pytest.mark.parametrize("fault", ["none", "powerline", "motion", "intermittent", "nan"])
def test_streaming_monitor_flags_equal_score_on_the_same_recording(fault):
    """Contacts bad from the start (drift, flat, hum: the latches), a fault from 1.5 s on."""
    x = _array_with_bad_contacts()
    monitor = QualityMonitor(1000.0).fit(x[:3])
    mask = np.zeros((1, 8, 8), dtype=bool)
    mask[0, 2:5, 3:6] = True
    seg = x[3:4]
    if fault == "nan":
        seg = seg.copy()
        seg[0, 0, 1500:1620, 2:5, 3:6] = np.nan
        seg[0, 0, 2000, 0, 0] = np.inf
    elif fault != "none":
        seg = with_fault(seg, fault, mask, 1500, fs=1000.0)
    report = monitor.score(seg)
    # Chunks of 20 (a window every 2.5 chunks) and of 37 (no alignment at all).
    for step in (20, 37):
        got = stream_monitor(StreamingQuality(monitor), seg[0], step)
        want = np.moveaxis(report.sample_mask(seg.shape[2])[0], 1, 0)  # (T, G, R, C)
        assert np.array_equal(got, want), step
    # Window by window: the criterion and the flagged-but-kept channels too.
    sq = StreamingQuality(monitor)
    w = monitor.window_samples
    crit, flagged = [], []
    for a in range(0, report.bad.shape[1] * w, w):
        sq.push(seg[0, :, a : a + w])
        crit.append(sq.criterion)
        flagged.append(sq.flagged)
    assert np.array_equal(np.stack(crit), report.criterion[0])
    assert np.array_equal(np.stack(flagged), report.flagged[0])
    assert report.bad[0].any()  # the bad contacts: the comparison is not between empty masks
    if fault == "nan":
        nonfinite = CRITERIA.index("nonfinite") + 1
        assert (report.criterion[0][:, 0, 2:5, 3:6] == nonfinite).any(axis=0).all()


@functools.cache
def monitor_paper() -> QualityMonitor:
    return QualityMonitor(2048.0).fit(emg_like(2, 4096, seed=20, fs=2048.0))


@pytest.mark.parametrize("fault", [*CONTACT_FAULTS, "zero", "nan"])
def test_streaming_monitor_at_paper_size_equals_score_with_every_fault(fault):
    """2 grids of 8 x 8 at 2048 Hz (the stream's fast paths at the size they were made for), a
    fault on electrodes of both grids from mid-recording, the samples time-major in memory and
    grid-major (the offline features' reductions follow the layout; the stream's are fixed)."""
    monitor = monitor_paper()
    clean = emg_like(1, 6144, seed=21, fs=2048.0)
    mask = np.zeros((2, 8, 8), dtype=bool)
    mask[0, 2:5, 3:6] = True
    mask[1, 0, 0:2] = True  # on the border too
    mask[1, 6, 4] = True
    onset = 3000
    if fault == "nan":
        seg = clean.copy()
        seg[0, :, onset : onset + 150][:, :, mask[0]] = np.nan
        seg[0, 1, onset + 700, 7, 7] = -np.inf
    else:
        seg = with_fault(clean, fault, mask, onset, fs=2048.0, seed=2)
    w = monitor.window_samples
    for layout in ("time-major", "grid-major"):
        x = np.ascontiguousarray(seg) if layout == "time-major" else np.moveaxis(
            np.ascontiguousarray(np.moveaxis(seg, 2, -1)), -1, 2)
        report = monitor.score(x)
        want = np.moveaxis(report.sample_mask(x.shape[2])[0], 1, 0)
        for step in (20, 37):
            assert np.array_equal(stream_monitor(StreamingQuality(monitor), x[0], step), want), (layout, step)
        sq = StreamingQuality(monitor)
        crit, flagged = [], []
        for a in range(0, report.bad.shape[1] * w, w):
            sq.push(x[0, :, a : a + w])
            crit.append(sq.criterion)
            flagged.append(sq.flagged)
        assert np.array_equal(np.stack(crit), report.criterion[0]), layout
        assert np.array_equal(np.stack(flagged), report.flagged[0]), layout
    # The fault is seen (the comparison is not between empty masks).
    assert report.bad[0, onset // w + 3 :][:, mask].any()


@pytest.mark.slow  # reads a real recording
def test_streaming_monitor_on_a_real_flexemg_trial_equals_score():
    from flexemg_helpers import real_flexemg_folder
    from robustemg.simulation.realism import read_flexemg_trials

    emg, _ = read_flexemg_trials(real_flexemg_folder())  # (n_trials, 1, T, 16, 4) at 1 kHz
    monitor = QualityMonitor(1000.0, QualityThresholds(mains_hz=60.0, high_hz=450.0)).fit(emg[:5])
    trial = emg[5:6]
    report = monitor.score(trial)
    got = stream_monitor(StreamingQuality(monitor), trial[0], 20)
    assert np.array_equal(got, np.moveaxis(report.sample_mask(trial.shape[2])[0], 1, 0))


# -- the decoder with a monitor


def test_a_fault_mid_stream_is_flagged_within_the_hysteresis_and_then_decoded_as_zeroed():
    monitor = monitor_1024()
    w, k = monitor.window_samples, monitor.thresholds.k
    clean = emg_like(1, 3072, seed=5)
    mask = np.zeros((2, 8, 8), dtype=bool)
    mask[0, 2:4, 3:5] = True  # four electrodes inside the centred 6x6 patch of grid 0
    mask[1, 0, 0] = True  # one outside the patch: monitored, not decoded
    onset = 1024 + 7  # not on a window's edge
    emg = with_fault(clean, "powerline", mask, onset)[0]
    step = 16
    events = []
    dec = make_decoder(monitor, step=step, on_quality_change=events.append)
    plain = make_decoder(None, step=step)
    per_sample = stream_monitor(StreamingQuality(monitor), emg, step)  # what dec's monitor sees
    flagged_at = np.full(mask.shape, -1)
    compared = past = 0
    r0, c0 = dec.offset
    for a in range(0, emg.shape[1] - step + 1, step):
        chunk = emg[:, a : a + step]
        scores, reference = dec.push(chunk), plain.push(chunk)
        end = a + step
        newly = dec.quality.bad & (flagged_at < 0)
        flagged_at[newly] = end
        if scores is None:
            continue
        static = dec.quality.bad[:, r0 : r0 + 6, c0 : c0 + 6]
        if (end // step) % 3 and end - 205 < max(flagged_at[mask].max(), onset):
            continue  # a third of the steps before the transition is past (forward is slow)
        # Every step, the transition included: forward on the plain decoder's window with the
        # electrodes zeroed where (at which samples) the monitor had them bad.
        window_mask = per_sample[end - 205 : end, :, r0 : r0 + 6, c0 : c0 + 6].transpose(1, 0, 2, 3)
        frames = np.where(window_mask, 0.0, plain.window()).astype(np.float32)
        with torch.no_grad(), fast_paths(enabled=False):
            expected = small_cnn()(torch.from_numpy(frames)[None])[0].numpy()
        np.testing.assert_allclose(scores, expected, rtol=0, atol=1e-5)
        compared += 1
        if end - 205 >= flagged_at[mask].max() >= 0 and (window_mask == static[:, None]).all():
            # Past the transition: the window is the plain one with those electrodes zeroed.
            assert static[0, 2 - r0 : 4 - r0, 3 - c0 : 5 - c0].all()
            np.testing.assert_allclose(scores, expected, rtol=0, atol=1e-5)
            assert np.abs(scores - reference).max() > 1e-4  # the mask changes the scores
            past += 1
    assert compared > 80 and past > 30
    # Flagged within the hysteresis: the window holding the onset, then k - 1 more (a chunk late at most).
    bound = (onset // w + k) * w + step - onset
    latency = flagged_at[mask] - onset
    assert (latency > 0).all() and (latency <= bound).all(), latency
    assert not per_sample[:onset].any()  # nothing flagged before the fault
    # Each change was reported: the faulty electrodes flagged, with the criterion and time.
    on = {(e.grid, e.row, e.col): e for e in events if e.bad}
    assert set(on) == {tuple(i) for i in np.argwhere(mask)}
    assert all(e.criterion in CRITERIA and onset / FS < e.time_s <= (onset + bound) / FS for e in on.values())
    assert str(on[(0, 2, 3)]).startswith("electrode grid 0 row 2 col 3: bad (")


def test_interpolate_replaces_a_flagged_electrode_by_its_live_neighbours():
    monitor = monitor_1024()
    emg = with_fault(emg_like(1, 2048, seed=6), "flat", np.pad(np.ones((1, 1, 1), bool), ((0, 1), (3, 4), (3, 4))),
                     512)[0]
    dec = make_decoder(monitor, mitigation="interpolate")
    mean, std = stats()
    signed = CausalPreprocessor(n_grids=2, fs=FS, mean=mean, std=std, offset=dec.offset, low_hz=10.0,
                                high_hz=500.0, order=4, patch=6, rectified=False)
    sq = StreamingQuality(monitor)
    r0, c0 = dec.offset
    checked = 0
    for a in range(0, emg.shape[1] - 15, 16):
        chunk = emg[:, a : a + 16]
        out = dec.push(chunk)
        bad = sq.push(chunk)[:, :, r0 : r0 + 6, c0 : c0 + 6].transpose(1, 0, 2, 3)
        z = signed(chunk)
        want = np.abs(mitigate(z, bad, "interpolate"))
        got = dec.window()[:, -16:] if out is not None else None
        if got is not None:
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
            checked += bad.any()
    assert checked > 20 and dec.quality.bad[0, 3, 3]


def test_a_nan_chunk_is_flagged_nonfinite_and_reset_gives_a_fresh_decoder(caplog):
    caplog.set_level("INFO", logger="robustemg.realtime.quality")
    monitor = monitor_1024()
    emg = emg_like(1, 2048, seed=7)[0]
    bad = emg.copy()
    bad[0, 600:760, 3, 3] = np.nan  # three windows of NaN: k of n fire
    bad[1, 600:760, 4, 2] = np.nan
    dec = make_decoder(monitor)
    seen, events = set(), []
    for a in range(0, 1200, 16):
        dec.push(bad[:, a : a + 16])
        events += dec.quality.events
        if dec.quality.bad.any() and a + 16 <= 760:  # while the NaN lasts (after it the held
            seen |= set(dec.quality.criteria()[dec.quality.bad])  # sample's jump may fire low_freq)
        if 600 <= a < 744:
            assert dec.dropped[0, 3 - dec.offset[0], 3 - dec.offset[1]]  # dropped for the chunk as before
    assert seen == {"nonfinite"}
    assert {(e.grid, e.row, e.col, e.criterion) for e in events if e.bad} == {(0, 3, 3, "nonfinite"),
                                                                               (1, 4, 2, "nonfinite")}
    assert any(not e.bad for e in events)  # cleared after m clean windows
    assert "electrode grid 0 row 3 col 3: bad (nonfinite) at 0." in caplog.text  # the log line of the change
    dec.reset()
    fresh = make_decoder(monitor)
    assert not dec.quality.bad.any() and dec.quality.n_windows == 0
    for a in range(0, 800, 16):
        got, want = dec.push(emg[:, a : a + 16]), fresh.push(emg[:, a : a + 16])
        assert (got is None and want is None) or np.array_equal(got, want)
        assert np.array_equal(dec.quality.bad, fresh.quality.bad)


def test_bad_quality_arguments_name_what_was_expected():
    with pytest.raises(ValueError, match="not fitted"):
        make_decoder(QualityMonitor(FS))
    with pytest.raises(ValueError, match="expected a fitted robustemg.faults.quality.QualityMonitor"):
        make_decoder(object())
    other_array = QualityMonitor(FS).fit(emg_like(2, 1024, seed=1, n_grids=1))
    with pytest.raises(ValueError, match=r"fitted on an array of \(1, 8, 8\).*stream's \(2, 8, 8\)"):
        make_decoder(other_array)
    other_fs = QualityMonitor(2048.0).fit(emg_like(2, 2048, seed=1, fs=2048.0))
    with pytest.raises(ValueError, match="fitted at fs=2048 Hz; expected the stream's fs=1024 Hz"):
        make_decoder(other_fs)
    with pytest.raises(ValidationError, match=r"'mitigation' = 'blur': expected one of \['zero', 'interpolate', 'none'\]"):
        make_decoder(monitor_1024(), mitigation="blur")
    sq = StreamingQuality(monitor_1024())
    with pytest.raises(ValueError, match=r"expected \(n_grids=2, n_samples, 8, 8\)"):
        sq.push(np.zeros((1, 16, 8, 8)))


def test_without_a_monitor_the_decoder_is_unchanged():
    emg = emg_like(1, 600, seed=8)[0]
    a, b = make_decoder(None), make_decoder(monitor_1024(), mitigation=None)
    for s in range(0, 600 - 15, 16):
        x, y = a.push(emg[:, s : s + 16]), b.push(emg[:, s : s + 16])
        assert (x is None and y is None) or np.array_equal(x, y)  # "none" only monitors
    assert a.quality is None and b.mitigation == "none"


@pytest.mark.slow  # builds the smoke grid's subject and replays it three times
def test_stream_command_with_a_fault_mid_stream(tmp_path, capsys):
    from robustemg import cli
    from robustemg.core.paths import repo_root
    from robustemg.experiment.config import load_run_config
    from robustemg.experiment.run import load_run_data, make_model
    from robustemg.models import save_model

    params = str(repo_root() / "params" / "smoke.yaml")
    folder = {"data.folder": str(tmp_path / "data")}
    cfg = load_run_config(params, model="cnn3d", augmentation="0", subject=1, overrides=folder)
    state = save_model(make_model(cfg, load_run_data(cfg)), tmp_path / "model.pt")
    argv = ["stream", "--model-state", str(state), "--params", params, "--speed", "0", "--segments", "2",
            "--set", f"data.folder={folder['data.folder']}"]
    assert cli.main([*argv, "--fault", "powerline", "--fault-at", "0.3", "--fault-electrodes", "0:3:3,1:2:4",
                     "--mitigation", "interpolate"]) == 0
    out = capsys.readouterr().out
    assert "fault powerline from 0.300 s on 2 electrode(s)" in out
    assert "detection latency per electrode" in out and "grid 0 row 3 col 3: flagged in" in out
    for name in ("monitor + interpolate", "no monitor", "zero dropout (true electrodes)"):
        assert out.count(name) == 2  # a decisions line and a step-time line
    assert "before the fault" in out and "p99" in out
    assert cli.main([*argv, "--fault", "nosuch"]) == cli.EXIT_USAGE
    assert "--fault='nosuch': expected one of" in capsys.readouterr().err
    assert cli.main([*argv, "--fault-at", "0.3"]) == cli.EXIT_USAGE
    assert cli.main([*argv, "--fault", "flat", "--fault-electrodes", "0:9:0"]) == cli.EXIT_USAGE
    assert "expected grid < 2, row < 8, col < 8" in capsys.readouterr().err


@pytest.mark.slow  # reads the real recordings, fits an LDA on them
def test_a_model_trained_on_flexemg_streams_a_real_trial_with_a_fault_mid_trial(tmp_path):
    import yaml

    from flexemg_helpers import real_flexemg_folder
    from robustemg.core.paths import repo_root
    from robustemg.experiment.config import load_run_config
    from robustemg.experiment.run import load_run_data, make_banks, make_model, train_model
    from robustemg.sources import get_source

    settings = yaml.safe_load((repo_root() / "params" / "flexemg.yaml").read_text())
    settings["data"]["folder"] = str(real_flexemg_folder())
    settings["data"]["flexemg"]["trim_s"] = 2.0  # 1 s of each 5 s span: the plumbing is the same
    settings["augment"] = {"n_train_masks": 2, "n_test_masks": 2, "mask_seed": 0}
    settings["faults"]["enabled"] = False
    params = tmp_path / "flexemg.yaml"
    params.write_text(yaml.safe_dump(settings, sort_keys=False))
    cfg = load_run_config(params, model="lda", augmentation="combined", subject=1, session=1)
    run = load_run_data(cfg, keep_segments=True)
    model = make_model(cfg, run)
    train_model(cfg, run, model, make_banks(cfg, run.n_grids), progress=False)
    pre, fs = cfg["preprocess"], run.segments.fs
    train_reps, _ = get_source("flexemg").splits(cfg["data"], 1, pre)
    monitor = QualityMonitor(fs, QualityThresholds.from_dict(cfg["faults"]["detector"])).fit(
        run.segments.select_repetitions(train_reps).emg)
    test = run.segments.select(np.flatnonzero(np.isin(run.segments.repetition, pre["test_repetitions"])))
    trial = test.emg[:1].astype(np.float64)  # (1, 1, T, 16, 4)
    common = dict(fs=fs, mean=run.prepared.mean, std=run.prepared.std, low_hz=pre["low_hz"], high_hz=pre["high_hz"],
                  order=pre["order"], window_samples=run.window_samples, step_samples=run.step_samples)
    dec = StreamingDecoder(model, **common, quality=monitor)
    plain = StreamingDecoder(model, **common)
    r0, c0 = dec.offset
    p, q = dec.patch
    mask = np.zeros(monitor.shape, dtype=bool)
    mask[0, r0 + 2 : r0 + 4, c0 + 1] = True  # two electrodes of the decoded patch
    onset = trial.shape[2] // 2
    emg = with_fault(trial, "powerline", mask, onset, fs=fs)[0]
    per_sample = stream_monitor(StreamingQuality(monitor), emg, run.step_samples)
    step, window = run.step_samples, run.window_samples
    compared = 0
    for a in range(0, emg.shape[1] - step + 1, step):
        scores, _ = dec.push(emg[:, a : a + step]), plain.push(emg[:, a : a + step])
        if scores is None:
            continue
        end = a + step
        zeroed = per_sample[end - window : end, :, r0 : r0 + p, c0 : c0 + q].transpose(1, 0, 2, 3)
        frames = np.where(zeroed, 0.0, plain.window()).astype(np.float32)
        expected = model.forward_windows(torch.from_numpy(frames)[None], window, step)[0, -1]
        np.testing.assert_allclose(scores, np.asarray(expected, dtype=np.float32), rtol=1e-5, atol=1e-5)
        compared += 1
    assert compared >= 10
    assert dec.quality.bad[mask].all()  # flagged after the onset, still flagged at the trial's end
    assert not per_sample[:onset][:, mask].any()
