"""The fault protocol: the zero fault with oracle zeroing is the dropout protocol, exactly; faults at the contacts."""

import warnings

import numpy as np
import pytest
import torch

from reference import prepare_subject
from robustemg.augmentation.masks import make_mask_banks
from robustemg.data import load_subject
from robustemg.evaluation.protocol import evaluate_dropout
from robustemg.faults.protocol import evaluate_faults
from robustemg.faults.quality import QualityMonitor
from robustemg.models import build_model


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


def _config(duration_s=0.6, context_s=0.2):
    return {"data": {"source": "synthetic", "duration_s": duration_s, "context_s": context_s,
                     "labels": "adjusted", "synthetic": {}}}


def test_raw_test_contacts_derive_to_the_test_channels(subject, synthetic_subject_file, tmp_path):
    import shutil

    import h5py

    from robustemg.data.derivation import differentiate
    from robustemg.faults.protocol import raw_test_contacts

    _, _, raw_test, _ = subject
    contacts = raw_test_contacts(_config(), synthetic_subject_file, raw_test)
    assert contacts.shape == raw_test.emg.shape and contacts.dtype == np.float32
    np.testing.assert_array_equal(differentiate(contacts), raw_test.emg)  # the loader's own segments
    assert not np.array_equal(contacts, raw_test.emg)  # contacts, not channels

    edited = shutil.copyfile(synthetic_subject_file, tmp_path / "s1.mat")
    with h5py.File(edited, "r+") as f:  # one channel changed after writing (HDF5 layout: c, r, t)
        f["emg_flexors"][3, 4, :] += 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        edited_test = load_subject(edited, duration_s=0.6, context_s=0.2).select_repetitions([2, 5])
    with pytest.raises(ValueError, match="do not derive to its channels"):
        raw_test_contacts(_config(), edited, edited_test)
    with pytest.raises(ValueError, match="not .* test repetitions in file order"):
        raw_test_contacts(_config(), synthetic_subject_file, raw_test.select(np.array([1, 0])))
    database = {**_config(), "data": {**_config()["data"], "source": "database"}}
    assert raw_test_contacts(database, synthetic_subject_file, raw_test) is None


def test_database_file_has_no_contacts(tmp_path, tiny_recording, write_v73):
    from robustemg.simulation.synthetic import file_contacts

    path = write_v73(tmp_path / "s1.mat", tiny_recording)
    assert file_contacts(path, [0, 10], 20) is None


def test_a_flat_contact_loses_its_emg_only_when_the_contacts_are_known(subject, synthetic_subject_file):
    """Through the derivation alone a flat contact is a DC step the band-pass removes (never
    flagged); replaced at the contact, its two channels read the neighbours' monopolar signals."""
    from robustemg.data.derivation import derivation_matrix
    from robustemg.faults.protocol import raw_test_contacts

    segments, prepared, raw_test, raw_train = subject
    model = tiny_model(3, 205, segments.fs)
    banks = make_mask_banks([0.25], n_train=2, n_test=2, seed=2)
    monitor = QualityMonitor(segments.fs).fit(raw_train.emg)
    kw = {"window_samples": 205, "step_samples": 102, "monitor": monitor, "faults": ["flat"], "rates": [0.25],
          "derivation": derivation_matrix(2, "column-major")}
    blind = evaluate_faults(model, raw_test, prepared, banks, **kw).detector_table()
    contacts = raw_test_contacts(_config(), synthetic_subject_file, raw_test)
    seen = evaluate_faults(model, raw_test, prepared, banks, contacts=contacts, **kw).detector_table()
    assert blind.loc[("flat", 0.25), "tp"] == 0
    assert seen.loc[("flat", 0.25), "recall"] > 0.25
    with pytest.raises(ValueError, match="contacts: shape"):
        evaluate_faults(model, raw_test, prepared, banks, contacts=contacts[:1], **kw)


def test_fault_examples_plot_takes_the_contacts(subject, synthetic_subject_file):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from robustemg.data.derivation import derivation_matrix
    from robustemg.faults.injection import FAULT_TYPES
    from robustemg.faults.protocol import raw_test_contacts
    from robustemg.report.faults import plot_fault_examples

    segments, prepared, raw_test, raw_train = subject
    monitor = QualityMonitor(segments.fs).fit(raw_train.emg)
    contacts = raw_test_contacts(_config(), synthetic_subject_file, raw_test)
    d = derivation_matrix(2, "column-major")
    traces = []
    for known in (None, contacts):
        fig = plot_fault_examples(raw_test, prepared, monitor, segment=1, derivation=d, contacts=known)
        assert len(fig.axes) == 2 * len(FAULT_TYPES)
        flat_raw = fig.axes[2 * FAULT_TYPES.index("flat")].lines[1].get_ydata()  # the faulted trace
        traces.append(np.asarray(flat_raw))
        plt.close(fig)
    # Through the derivation a flat contact adds an offset and the amplifier's microvolts of
    # noise to the channel; at the contact it replaces the contact's EMG.
    blind, seen = traces
    clean = raw_test.emg[1, 0, :, 3, 3]
    assert np.std(blind - clean) < 2e-3 * np.sqrt(2)  # at most 2 uV RMS at each of the channel's contacts
    assert np.std(seen - clean) > np.std(clean)  # the channel reads the neighbour's monopolar signal
