"""The FlexEMG reader against the real files (skipped, saying why, where they are absent)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from flexemg_helpers import real_flexemg_folder
from robustemg.data import DatabaseError
from robustemg.data.flexemg import (
    class_names,
    gesture_spans,
    read_arraymap,
    read_session,
    read_trial,
    session_folder,
    trial_files,
)

pytestmark = pytest.mark.slow  # real recordings


@pytest.fixture(scope="module")
def root():
    return real_flexemg_folder()


def _upstream(path):
    """The trial as loadmat gives it, read here independently of the reader."""
    mat = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    return mat["raw"], mat["p"]


def test_arraymap_places_three_channels_by_hand(root):
    arraymap = read_arraymap(root / "arraymap.mat")
    # Read off the upstream arraymap by hand: the first row is channels 29..32,
    # row 8 (index 7) starts with channel 1, row 9 (index 8) with 64, the last ends with 33.
    assert arraymap[0, 0] == 29 and arraymap[7, 0] == 1 and arraymap[15, 3] == 33
    path = trial_files(session_folder(root, 1, 1, "train"))[1]
    raw, p = _upstream(path)
    trial = read_trial(path, arraymap)
    assert trial.emg.shape == (28000, 16, 4) and trial.emg.dtype == np.float32
    lsb = float(p.lsbmV)
    for (r, c), column in (((0, 0), 28), ((7, 0), 0), ((15, 3), 32)):
        np.testing.assert_allclose(trial.emg[:, r, c], raw[:, column] * lsb, rtol=1e-6)


def test_mv_scaling(root):
    path = trial_files(session_folder(root, 1, 3, "test"))[4]
    raw, p = _upstream(path)
    assert raw.dtype == np.uint16 and raw.shape == (28000, 96)
    assert float(p.lsbmV) == pytest.approx(0.00305176, rel=1e-6)  # the README's value
    trial = read_trial(path, read_arraymap(root / "arraymap.mat"))
    # The unused columns 65..96 never reach the grid; the 64 used ones all do, once each.
    assert not raw[:, 64:].any()
    np.testing.assert_allclose(
        np.sort(trial.emg.reshape(28000, 64), axis=1),
        np.sort(raw[:, :64].astype(np.float64) * 0.0030517578125, axis=1),
        rtol=1e-6,
    )
    assert trial.lsb_mv == pytest.approx(0.0030517578125)


def test_session_shapes_and_labels_follow_the_sequence(root):
    session = read_session(root, 1, 1, "train")
    # 10 trials x (rest + 4 gestures), each 5 s minus 0.5 s at both ends, 0.25 s context each side.
    assert session.emg.shape == (50, 4000 + 500, 16, 4)
    assert session.context_samples == 250 and session.fs == 1000.0
    assert class_names() == ("Rest", "Fist", "Raise", "Lower", "Open")
    for k, path in enumerate(session.files):
        raw, p = _upstream(path)
        rows = slice(5 * k, 5 * k + 5)
        sequence = [int(g) for g in np.atleast_1d(p.sequence)]
        assert session.trial[rows].tolist() == [k + 1] * 5
        # Rest first (class 0), then the gestures in p.sequence order (1-based labelnames = class).
        assert session.gesture[rows].tolist() == [0, *sequence]
        # genlabels.m: gesture j spans timerest + (j-1)*timegest + (1..timegest); +500 trim.
        assert session.start[rows].tolist() == [500, 5500, 10500, 15500, 20500]
        # The segment of the gesture in position 2: the raw samples 10000+500-250 .. 15000-500+250.
        seg = session.emg[5 * k + 2]
        np.testing.assert_allclose(seg[:, 0, 0], raw[10250:14750, 28] * float(p.lsbmV), rtol=1e-6)


def test_without_rest_gestures_are_zero_based(root):
    session = read_session(root, 1, 2, "test", include_rest=False, trials=[1, 2])
    assert session.emg.shape == (8, 4500, 16, 4)
    _, p = _upstream(session.files[0])
    assert session.gesture[:4].tolist() == [int(g) - 1 for g in p.sequence]


def test_gesture_spans_by_hand():
    spans = gesture_spans([3, 4, 2, 1], timerest=5000, timegest=5000)
    assert spans.tolist() == [[3, 5000, 10000], [4, 10000, 15000], [2, 15000, 20000], [1, 20000, 25000]]
    two = gesture_spans([1, 2], timerest=10, timegest=3, reps=2)
    # Repetition 2 starts at timerest + (n*timegest + timerest) = 10 + 16.
    assert two.tolist() == [[1, 10, 13], [2, 13, 16], [1, 26, 29], [2, 29, 32]]


def test_bad_requests_name_what_is_wrong(root, tmp_path):
    with pytest.raises(ValueError, match="session 2 split 'train'"):
        session_folder(root, 1, 2, "train")
    with pytest.raises(ValueError, match="context_s"):
        read_session(root, 1, 1, "train", trim_s=0.1, context_s=0.25)
    with pytest.raises(DatabaseError, match="session folder not found"):
        read_session(tmp_path, 1, 1, "train")
    bad = tmp_path / "001-001.mat"
    scipy.io.savemat(bad, {"raw": np.zeros((10, 96), dtype=np.uint16)})
    with pytest.raises(DatabaseError, match="variable 'p': missing"):
        read_trial(bad, read_arraymap(root / "arraymap.mat"))
