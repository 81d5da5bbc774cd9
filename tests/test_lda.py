"""The LDA baseline: features against hand computation, the exact fit against scikit-learn,
the protocol against the window-by-window loop, and augmentation's effect on robustness."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis

from reference import evaluate_dropout_reference
from robustemg.augmentation.masks import make_mask_banks
from robustemg.core.paths import repo_root
from robustemg.data import Segments
from robustemg.evaluation.lda import evaluate_dropout_lda
from robustemg.evaluation.protocol import evaluate_dropout
from robustemg.experiment import run as experiment
from robustemg.experiment.config import ConfigError, load_run_config
from robustemg.models.lda.features import sliding_features, window_features
from robustemg.models.lda.model import LDADecoder
from robustemg.models.lda.training import fit_lda
from robustemg.training.datasets import WindowDataset

torch.set_num_threads(1)

# ------------------------------------------------------------------------ features


def numpy_features(x: np.ndarray, zc_threshold: float, ssc_threshold: float) -> np.ndarray:
    """Hudgins' definitions sample by sample, in plain Python over a 1-D window."""
    w = len(x)
    mav = sum(abs(v) for v in x) / w
    wl = sum(abs(x[t + 1] - x[t]) for t in range(w - 1))
    zc = sum(
        1 for t in range(w - 1) if x[t] * x[t + 1] < 0 and abs(x[t] - x[t + 1]) >= zc_threshold
    )
    ssc = 0
    for t in range(1, w - 1):
        peak = x[t] > x[t - 1] and x[t] > x[t + 1]
        trough = x[t] < x[t - 1] and x[t] < x[t + 1]
        big = abs(x[t] - x[t - 1]) >= ssc_threshold or abs(x[t] - x[t + 1]) >= ssc_threshold
        ssc += (peak or trough) and big
    rms = np.sqrt(sum(v * v for v in x) / w)
    return np.array([mav, wl, zc, ssc, rms])


#: A hand-made signal with zero samples, a flat step and differences of 0.5, 1, 1.5, 2, 3.
SIGNAL = np.array([0.0, 1.0, -1.0, -1.0, 0.5, -0.5, 2.0, 0.0, 1.5, -1.5, 0.0, 0.5])


def test_features_of_a_hand_made_window_by_hand():
    x = torch.tensor(SIGNAL)
    # Crossings (strict sign change): 1->-1 (|d|=2), -1->0.5 (1.5), 0.5->-0.5 (1), -0.5->2 (2.5),
    # 1.5->-1.5 (3). Threshold 2 sits exactly on the first difference: >= keeps it.
    # Strict extrema at t=1 (peak; |d| 1 and 2), t=4 (peak; 1.5, 1), t=5 (trough; 1, 2.5),
    # t=6 (peak; 2.5, 2), t=7 (trough; 2, 1.5), t=8 (peak; 1.5, 3). t=2, 3 are flat, t=9 is a
    # trough (3, 1.5), t=10 is not an extremum. Threshold 2.5 sits exactly on t=5's and t=6's.
    got = window_features(x, zc_threshold=2.0, ssc_threshold=2.5).numpy()
    mav = np.abs(SIGNAL).mean()
    wl = np.abs(np.diff(SIGNAL)).sum()  # 1+2+0+1.5+1+2.5+2+1.5+3+1.5+0.5 = 16.5
    assert wl == 16.5
    expected = [mav, wl, 3, 4, np.sqrt(np.mean(SIGNAL**2))]  # zc: 2, 2.5, 3; ssc: t=5, 6, 8, 9
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    np.testing.assert_allclose(got, numpy_features(SIGNAL, 2.0, 2.5), rtol=1e-12)
    # Just above a difference's value drops it (zc 2 -> 2 crossings lose the |d|=2 one).
    above = window_features(x, zc_threshold=np.nextafter(2.0, 3.0), ssc_threshold=0.0).numpy()
    assert above[2] == 2 and above[3] == 7


@pytest.mark.parametrize("thresholds", [(0.0, 0.0), (1.0, 1.5), (2.5, 2.0)])
def test_window_and_sliding_features_equal_the_python_definitions(thresholds):
    zc_t, ssc_t = thresholds
    rng = np.random.default_rng(3)
    # Values on a 0.5 grid, so that differences land exactly on the thresholds.
    signals = rng.integers(-4, 5, size=(3, 2, 60)) * 0.5
    window, step = 12, 5
    slide = sliding_features(torch.tensor(signals), window, step, zc_threshold=zc_t, ssc_threshold=ssc_t)
    starts = range(0, 60 - window + 1, step)
    assert slide.shape == (3, 2, len(starts), 5)
    for i in range(3):
        for j in range(2):
            for w, s in enumerate(starts):
                want = numpy_features(signals[i, j, s : s + window], zc_t, ssc_t)
                one = window_features(torch.tensor(signals[i, j, s : s + window]), zc_threshold=zc_t,
                                      ssc_threshold=ssc_t)
                np.testing.assert_allclose(one.numpy(), want, rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(slide[i, j, w].numpy(), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("thresholds", [(0.0, 0.0), (0.3, 0.3)])
def test_a_zeroed_channel_has_zero_features_so_masking_commutes(thresholds):
    zc_t, ssc_t = thresholds
    assert (window_features(torch.zeros(7, 20), zc_threshold=zc_t, ssc_threshold=ssc_t) == 0).all()
    seg = random_segments(n_classes=3, per_class=1, n_samples=30)
    masks = make_mask_banks([0.0, 0.5], n_train=3, n_test=1, seed=1).train[0.5]  # (3, 2, 6, 6)
    model = LDADecoder(n_grids=2, n_times=10, n_outputs=3, zc_threshold=zc_t, ssc_threshold=ssc_t)
    masked = WindowDataset(seg, 10, 4, masks=masks)
    clean = WindowDataset(seg, 10, 4)
    items = np.arange(len(masked))
    where = masked.decode(items)
    xm, _ = masked.get_batch(items)
    xc, _ = clean.get_batch(clean.encode(0, where.segment, where.offset, where.window))
    keep = np.repeat(~masks.reshape(3, -1), 5, axis=1)[where.copy]  # (n_items, 360)
    np.testing.assert_array_equal(model.window_features(xm).numpy(), model.window_features(xc).numpy() * keep)


# ------------------------------------------------------------------------ fit


def random_segments(n_classes=3, per_class=2, n_samples=40, seed=0, fs=100.0):
    """Signed noise whose per-electrode amplitude depends on the class: LDA-separable.

    The class amplitudes are the same for every ``seed`` (train and test share them).
    """
    rng = np.random.default_rng(seed)
    gesture = np.repeat(np.arange(n_classes), per_class)
    gain = 1.0 + np.random.default_rng(99).random((n_classes, 2, 1, 8, 8)) * 2.0
    emg = rng.standard_normal((gesture.size, 2, n_samples, 8, 8)) * gain[gesture]
    return Segments(
        emg=emg.astype(np.float32),
        gesture=gesture.astype(np.int64),
        repetition=np.resize([2, 5], gesture.size).astype(np.int64),
        fs=fs,
        subject="t",
    )


@pytest.mark.parametrize("shrinkage", [None, 0.3])
@pytest.mark.parametrize("offsets", ["all", [(0, 0), (2, 1)]])
def test_fit_equals_sklearn_on_the_materialised_augmented_features(shrinkage, offsets):
    # 9 segments x 26 windows x 2 offsets: more clean items than the 360 features, so that
    # the unshrunk covariance is invertible and the coefficients are unique.
    seg = random_segments(n_classes=3, per_class=3, n_samples=60)
    masks = make_mask_banks([0.0, 0.25, 0.75], n_train=2, n_test=1, seed=4, mask_grids="independent")
    copies = np.concatenate([np.zeros((1, 2, 6, 6), bool), masks.train[0.25], masks.train[0.75]])
    # 5 outputs with gesture 3 and 4 absent from training: they score -inf.
    model = LDADecoder(n_grids=2, n_times=10, n_outputs=5, zc_threshold=0.2, ssc_threshold=0.1,
                       shrinkage=shrinkage)
    history = fit_lda(model, seg, masks=copies, offsets=offsets, window_samples=10, step_samples=2)
    data = WindowDataset(seg, 10, 2, masks=copies, offsets=offsets)
    x, y = data.get_batch(np.arange(len(data)))  # every item, masks applied to the signals
    features = model.window_features(x).numpy() / model.feature_scale_.detach().numpy()
    reference = LinearDiscriminantAnalysis(solver="lsqr", shrinkage=shrinkage).fit(features, y.numpy())
    coef, intercept = model.coef_.detach().numpy(), model.intercept_.detach().numpy()
    np.testing.assert_allclose(coef[:3], reference.coef_, rtol=1e-7, atol=1e-9 * np.abs(reference.coef_).max())
    np.testing.assert_allclose(intercept[:3], reference.intercept_, rtol=1e-7)
    assert np.isneginf(intercept[3:]).all() and (coef[3:] == 0).all()
    scores = model(x).numpy()
    assert (scores.argmax(1) == reference.predict(features)).all()
    assert history.loc[0, "train_acc"] == pytest.approx(reference.score(features, y.numpy()))
    assert history.loc[0, "n_windows"] == len(data)
    log_post = reference.predict_log_proba(features)[np.arange(len(y)), y.numpy()]
    assert history.loc[0, "train_loss"] == pytest.approx(-log_post.mean(), rel=1e-6)


def test_npz_round_trip_without_pickle(tmp_path):
    seg = random_segments(n_samples=30)
    model = LDADecoder(n_grids=2, n_times=10, n_outputs=3, shrinkage=None)
    fit_lda(model, seg, masks=None, offsets="center", window_samples=10, step_samples=5)
    back = LDADecoder.load_npz(model.save_npz(tmp_path / "lda.npz"))
    assert back.hparams == model.hparams
    x = torch.from_numpy(seg.emg[:2, :, :10, 1:7, 1:7])
    assert torch.equal(back(x), model(x))
    with np.load(tmp_path / "lda.npz", allow_pickle=False) as data:
        assert {"coef", "intercept", "feature_scale", "shrinkage"} <= set(data.files)


# ------------------------------------------------------------------------ protocol


@pytest.mark.parametrize("offsets", ["center", "all"])
def test_protocol_paths_equal_the_window_by_window_loop(offsets):
    train = random_segments(n_classes=3, per_class=2, n_samples=30, seed=1)
    test = random_segments(n_classes=3, per_class=1, n_samples=30, seed=2)
    banks = make_mask_banks([0.0, 0.1, 0.25, 0.5, 0.75], n_train=2, n_test=4, seed=5)
    model = LDADecoder(n_grids=2, n_times=10, n_outputs=3, shrinkage=0.5)
    # Clean training only, so that dropout visibly changes predictions.
    fit_lda(model, train, masks=None, offsets="all", window_samples=10, step_samples=5)
    geometry = {"window_samples": 10, "step_samples": 4, "offsets": offsets}
    loop = evaluate_dropout_reference(model, test, banks, **geometry)
    fast = evaluate_dropout_lda(model, test, banks, **geometry)
    generic = evaluate_dropout(model, test, banks, batch_size=5, **geometry)
    accuracy = loop.per_mask["accuracy"]
    assert accuracy.nunique() > 3, "the masks should change the accuracy"
    for result in (fast, generic):
        assert result.per_mask.equals(loop.per_mask)
        for rate, cm in loop.confusion.items():
            np.testing.assert_array_equal(result.confusion[rate], cm)


# ------------------------------------------------------------------------ a grid run


def test_grid_files_name_lda_and_refuse_online(tmp_path):
    cfg = load_run_config(repo_root() / "params" / "demo.yaml", model="lda", augmentation="combined", subject=1)
    assert cfg["model"] == "lda" and "lda" in cfg["model_options"]
    for name in ("demo", "paper"):
        text = (repo_root() / "params" / f"{name}.yaml").read_text()
        assert "lda" in text.split("grid:")[1].split("\n")[1]
    with pytest.raises(ConfigError, match="model 'ldx'"):
        load_run_config(repo_root() / "params" / "demo.yaml", model="ldx", augmentation="0", subject=1)
    with pytest.raises(ConfigError, match="model 'lda' with augmentation 'online'.*cannot run"):
        load_run_config(repo_root() / "params" / "smoke.yaml", model="lda", augmentation="online", subject=1)
    # The training step keeps its own guard for configs built by hand.
    smoke = load_run_config(repo_root() / "params" / "smoke.yaml", model="lda", augmentation="0",
                            subject=1, overrides={"data.folder": str(tmp_path)})
    smoke["augmentation"] = "online"
    run = experiment.load_run_data(smoke)
    banks = experiment.make_banks(smoke, run.n_grids)
    with pytest.raises(ValueError, match="online"):
        experiment.train_model(smoke, run, experiment.make_model(smoke, run), banks, progress=False)


@pytest.mark.slow  # trains two decoders to accuracy
def test_augmented_lda_is_more_robust_than_clean_on_the_smoke_subject(tmp_path):
    accuracy = {}
    for augmentation in ("0", "combined"):
        cfg = load_run_config(
            repo_root() / "params" / "smoke.yaml", model="lda", augmentation=augmentation, subject=1,
            overrides={"data.folder": str(tmp_path), "augment.n_test_masks": 10},
        )
        result = experiment.run_experiment(cfg, progress=False)
        assert isinstance(result.model, LDADecoder)
        # The LDA sees the signed signal (zero crossings need it), the networks the rectified one.
        assert experiment.load_run_data(cfg).prepared.train.emg.min() < 0
        accuracy[augmentation] = result.accuracy_by_rate
    assert accuracy["combined"][0.25] > accuracy["0"][0.25]


def test_unrectified_preparation_is_the_signed_signal_of_the_rectified_one(synthetic_subject_file):
    from robustemg.preprocessing.prepare import load_prepared_subject

    kwargs = {"duration_s": 0.6, "context_s": 0.1}
    rectified = load_prepared_subject(synthetic_subject_file, **kwargs)
    signed = load_prepared_subject(synthetic_subject_file, rectified=False, **kwargs)
    for split in ("train", "test"):
        a, b = getattr(rectified, split).emg, getattr(signed, split).emg
        assert b.min() < 0
        np.testing.assert_array_equal(np.abs(b), a)
    np.testing.assert_array_equal(signed.mean, rectified.mean)
