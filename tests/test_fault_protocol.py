"""The fault protocol: the zero fault with oracle zeroing is the dropout protocol, exactly."""

import warnings

import numpy as np
import pytest
import torch

from robustemg._reference import prepare_subject
from robustemg.augment import make_mask_banks
from robustemg.data import load_subject
from robustemg.evaluate import evaluate_dropout
from robustemg.fault_protocol import evaluate_faults
from robustemg.models import build_model
from robustemg.quality import QualityMonitor

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def subject(synthetic_subject_file):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        segments = load_subject(synthetic_subject_file, duration_s=0.6, context_s=0.2)
    prepared = prepare_subject(segments)
    raw_test = segments.select_repetitions([2, 5])
    raw_train = segments.select_repetitions([1, 3, 4])
    return segments, prepared, raw_test, raw_train


def tiny_model(n_outputs, n_times, fs):
    torch.manual_seed(0)
    return build_model("cnn3d", n_grids=2, n_times=n_times, n_outputs=n_outputs, width=0.125,
                       time_scale=fs / 2048, seed=0)


@pytest.mark.parametrize("offsets,batch_size", [("center", 16), ("all", 4)])
def test_zero_fault_with_oracle_zero_equals_evaluate_dropout(subject, offsets, batch_size):
    segments, prepared, raw_test, _ = subject
    window, step = 205, 51
    model = tiny_model(3, window, segments.fs)
    banks = make_mask_banks([0.0, 0.25, 0.5], n_train=2, n_test=2, seed=1)
    rates = [0.0, 0.25, 0.5]
    ref = evaluate_dropout(model, prepared.test, banks, window_samples=window, step_samples=step,
                           rates=rates, offsets=offsets, batch_size=batch_size)
    got = evaluate_faults(model, raw_test, prepared, banks, window_samples=window, step_samples=step,
                          faults=["zero"], rates=rates, offsets=offsets, handlings=["oracle-zero", "none"],
                          batch_size=batch_size)
    mine = got.per_mask[got.per_mask["handling"] == "oracle-zero"].reset_index(drop=True)
    assert list(mine["rate"]) == list(ref.per_mask["rate"])
    assert list(mine["mask"]) == list(ref.per_mask["mask"])
    np.testing.assert_array_equal(mine["accuracy"].to_numpy(), ref.per_mask["accuracy"].to_numpy())
    none = got.per_mask[got.per_mask["handling"] == "none"]["accuracy"].to_numpy()
    np.testing.assert_array_equal(none, ref.per_mask["accuracy"].to_numpy())  # the zero fault is the dropout


def test_every_fault_and_handling_runs_and_oracle_detection_is_counted(subject):
    segments, prepared, raw_test, raw_train = subject
    window, step = 205, 102
    model = tiny_model(3, window, segments.fs)
    banks = make_mask_banks([0.25], n_train=2, n_test=2, seed=2)
    monitor = QualityMonitor(segments.fs).fit(raw_train.emg)
    res = evaluate_faults(model, raw_test, prepared, banks, window_samples=window, step_samples=step,
                          monitor=monitor, rates=[0.25], n_masks=1)
    table = res.accuracy_table()
    assert table.shape == (8, 5) and np.isfinite(table.to_numpy()).all()
    det = res.detector_table()
    assert (det["tp"] + det["fn"] > 0).all()
    assert det.loc[("powerline", 0.25), "recall"] > 0.8  # windows of 0.6 s segments, hysteresis warm-up included
    metrics = res.metrics()
    assert "fault_powerline_25_detect-zero" in metrics and "fault_flat_25_recall" in metrics


def test_bad_input_names_the_parameter(subject):
    segments, prepared, raw_test, _ = subject
    model = tiny_model(3, 205, segments.fs)
    banks = make_mask_banks([0.25], n_train=2, n_test=2, seed=2)
    kw = {"window_samples": 205, "step_samples": 102, "rates": [0.25]}
    with pytest.raises(ValueError, match="faults='hum'"):
        evaluate_faults(model, raw_test, prepared, banks, faults=["hum"], **kw)
    with pytest.raises(ValueError, match="handlings="):
        evaluate_faults(model, raw_test, prepared, banks, handlings=["ignore"], **kw)
    with pytest.raises(ValueError, match="monitor"):
        evaluate_faults(model, raw_test, prepared, banks, handlings=["detect-zero"], **kw)
