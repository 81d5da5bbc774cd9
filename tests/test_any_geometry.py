"""Every stage on a second array: one 16x4 monopolar grid at 1 kHz (FlexEMG-like), synthetic.

The paper's geometry is pinned in test_paper_geometry.py; here the same
equivalences the suite checks at 8x8 (protocol vs the window-by-window
reference, LDA paths, zero fault vs the dropout protocol, streaming vs
offline) hold on 1 x 16 x 4 with the default 14x4 patch, and bad geometry
settings are refused naming the setting.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import yaml

from model_helpers import randomise_
from reference import evaluate_dropout_reference, prepare_subject
from robustemg.augmentation import masks as augment
from robustemg.augmentation.masks import (
    OnlineMasks,
    default_patch,
    make_mask_banks,
    n_distinct_masks,
    ring_counts,
    ring_index,
    ring_sizes,
    shift_offsets,
)
from robustemg.data import Segments
from robustemg.data.derivation import channels_of_contact, derivation_matrix
from robustemg.data.geometry import DATABASE_GEOMETRY, ArrayGeometry
from robustemg.data.loader import check_subject_header
from robustemg.evaluation.lda import evaluate_dropout_lda
from robustemg.evaluation.protocol import evaluate_dropout
from robustemg.faults.protocol import evaluate_faults
from robustemg.models import CNN3D, CapsNet3D, build_model, fast_paths
from robustemg.models.base import spatial_kernels
from robustemg.models.lda.model import LDADecoder
from robustemg.models.lda.training import fit_lda
from robustemg.preprocessing.prepare import load_prepared_subject
from robustemg.realtime import StreamingDecoder
from robustemg.simulation.synthetic import monopolar_contacts
from robustemg.sources import get_source
from robustemg.training.datasets import SegmentDataset

REPO = Path(__file__).resolve().parents[1]
FLEX = {"n_grids": 1, "grid": [16, 4], "recording": "monopolar", "fs": 1000.0, "n_gestures": 3,
        "n_repetitions": 5, "movement_s": 1.5, "rest_s": 0.6}
PATCH = (14, 4)
GEOMETRY = ArrayGeometry(1, 16, 4, 1000.0, "monopolar", ("grid1",))


def data_section(folder: Path) -> dict:
    return {"source": "synthetic", "folder": str(folder), "synthetic": dict(FLEX), "duration_s": 0.6,
            "context_s": 0.1, "labels": "adjusted"}


@pytest.fixture(scope="module")
def flex(tmp_path_factory):
    """The 16x4 subject: its file, data section, raw segments and prepared subject."""
    folder = tmp_path_factory.mktemp("flex")
    data = data_section(folder)
    source = get_source("synthetic")
    path = source.ensure_subject_file(data, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        segments = source.load_segments(path, data)
        prepared = load_prepared_subject(
            path, duration_s=0.6, context_s=0.1, high_hz=450.0, opener=source.opener(data),
            train_repetitions=(1, 3, 4), test_repetitions=(2, 5),
        )
    return path, data, segments, prepared


def random_segments(n_classes=3, per_class=1, n_samples=44, seed=0, shape=(1, 16, 4)) -> Segments:
    rng = np.random.default_rng(seed)
    n = n_classes * per_class
    g, r, c = shape
    emg = np.abs(rng.standard_normal((n, g, n_samples, r, c))).astype(np.float32)
    return Segments(emg, np.repeat(np.arange(n_classes), per_class).astype(np.int64),
                    np.resize([2, 5], n).astype(np.int64), 1000.0, "t", geometry=GEOMETRY)


# ----------------------------------------------------------------------------- data


def test_simulator_writes_and_the_loader_reads_the_16x4_array(flex):
    path, data, segments, prepared = flex
    assert get_source("synthetic").geometry(data) == GEOMETRY
    assert segments.geometry == GEOMETRY and prepared.train.geometry == GEOMETRY
    assert segments.emg.shape[1:] == (1, 800, 16, 4)  # 0.6 s + 2 x 0.1 s at 1 kHz
    with h5py.File(path) as f:
        assert f["emg_grid1"].shape[:2] == (4, 16)  # h5py (cols, rows, N): MATLAB [N, 16, 4]
        assert "emg_extensors" not in f
        n_file = f["emg_grid1"].shape[2]
    # A monopolar file holds the contacts themselves.
    contacts = monopolar_contacts(1, 0, 500, **FLEX)  # (1, 500, 16, 4), the subject's seed is 1
    with h5py.File(path) as f:
        assert n_file > 500
        np.testing.assert_array_equal(f["emg_grid1"][:, :, :500].transpose(2, 1, 0), contacts[0])
    # The prepared subject is bit for bit the reference preparation of the loaded segments.
    ref = prepare_subject(segments, high_hz=450.0)
    np.testing.assert_array_equal(prepared.train.emg, ref.train.emg)
    np.testing.assert_array_equal(prepared.test.emg, ref.test.emg)
    assert prepared.mean.shape == (1, 16, 4)
    assert check_subject_header(path, "adjusted", GEOMETRY) is None
    assert "missing variable(s) ['emg_extensors', 'emg_flexors']" in check_subject_header(path, "adjusted", DATABASE_GEOMETRY)


def test_contact_rule_monopolar_one_channel_differential_two():
    assert GEOMETRY.contacts_per_channel == 1 and GEOMETRY.derivation() is None
    diff = ArrayGeometry(1, 16, 4, 1000.0, "differential")
    d = diff.derivation()
    assert d.shape == (64, 64)
    # Every contact enters exactly two channels (+1 and -1), every channel holds two contacts.
    assert ((d != 0).sum(axis=0) == 2).all() and ((d != 0).sum(axis=1) == 2).all()
    np.testing.assert_array_equal(d, derivation_matrix(1, "column-major", (16, 4)))
    # Column-major on 16 rows: contact (3, 1) is channel 19; it also enters channel 18 = (2, 1).
    assert channels_of_contact(0, 3, 1, 1, "column-major", (16, 4)) == [(0, 3, 1, -1), (0, 2, 1, 1)]
    assert diff.contacts_per_channel == 2


# ----------------------------------------------------------------------------- masks and shifts


def test_rings_and_masks_per_ring_on_rectangular_patches():
    # Rings by distance to the border: 14x4 has a border of 2*4 + 2*12 = 32 and a 12x2 core.
    assert ring_sizes(PATCH) == (32, 24)
    assert ring_sizes((16, 4)) == (36, 28) and ring_sizes((3, 5)) == (12, 3) and ring_sizes((1, 4)) == (4,)
    np.testing.assert_array_equal(ring_index((3, 5)), [[0, 0, 0, 0, 0], [0, 1, 1, 1, 0], [0, 0, 0, 0, 0]])
    # The largest-remainder rule by hand: 0.1 * 56 = 5.6 -> 6; 3.2 + 2.4 -> (3, 2) + one to the inner ring.
    assert ring_counts(0.1, PATCH) == (3, 3)
    assert ring_counts(0.25, PATCH) == (8, 6)
    assert ring_counts(0.5, PATCH) == (16, 12)
    assert ring_counts(0.75, PATCH) == (24, 18)
    assert n_distinct_masks(0.1, PATCH) == math.comb(32, 3) * math.comb(24, 3)
    rings = ring_index(PATCH)
    banks = make_mask_banks(augment.TEST_RATES, n_train=6, n_test=30, seed=0, n_grids=1, size=PATCH)
    assert banks.shape == PATCH and banks.size == PATCH
    for rate in augment.TRAIN_RATES:
        train, test = banks.train[rate], banks.test[rate]
        assert train.shape == (6, 1, 14, 4) and test.shape == (30, 1, 14, 4)
        for mask in np.concatenate([train, test])[:, 0]:
            assert tuple(int(mask[rings == k].sum()) for k in range(2)) == ring_counts(rate, PATCH)
        keys = {m.tobytes() for m in np.concatenate([train, test])}
        assert len(keys) == 36  # pairwise distinct, the test bank disjoint from the training bank
    online = OnlineMasks(seed=3, size=PATCH).masks(1, np.arange(50), 1)
    assert online.shape == (50, 1, 14, 4)
    counts = {tuple(int(m[rings == k].sum()) for k in range(2)) for m in online[:, 0]}
    assert counts <= {ring_counts(r, PATCH) for r in augment.TEST_RATES}


def test_default_patch_and_shift_rule():
    assert default_patch((8, 8)) == (6, 6)
    assert default_patch((16, 4)) == PATCH
    assert default_patch((8, 16)) == (6, 14)
    assert shift_offsets((16, 4), PATCH) == [(0, 0), (1, 0), (2, 0)]  # no room across the 4 columns
    assert shift_offsets((16, 4), (16, 4)) == [(0, 0)]
    assert shift_offsets((8, 16), (6, 14)) == [(r, c) for r in range(3) for c in range(3)]
    assert shift_offsets((7, 8), (6, 6)) == [(r, c) for r in range(2) for c in range(3)]  # room for one
    assert shift_offsets((12, 12), (6, 6)) == [(r, c) for r in (2, 3, 4) for c in (2, 3, 4)]  # +/-1 of the centre
    ds = SegmentDataset(random_segments(), window_samples=20, step_samples=4, patch_size=PATCH)
    assert ds.offsets == [(0, 0), (1, 0), (2, 0)] and len(ds) == 3 * 3
    x, _ = ds.get_batch([0, 1, 2])
    seg = ds.segments.emg
    for k, (r, c) in enumerate(ds.offsets):
        np.testing.assert_array_equal(x[k].numpy(), seg[0, :, :, r : r + 14, c : c + 4])


# ----------------------------------------------------------------------------- models


def test_networks_take_the_patch_shape():
    assert spatial_kernels((6, 6), 5) == [(2, 2)] * 5
    assert spatial_kernels(PATCH, 5) == [(2, 2)] * 3 + [(2, 1)] * 2
    cnn = CNN3D(n_grids=1, n_times=200, n_outputs=3, patch=PATCH, width=0.125, time_scale=0.5, seed=0)
    caps = CapsNet3D(n_grids=1, n_times=200, n_outputs=3, patch=PATCH, width=0.0625, time_scale=0.5, seed=0)
    x = torch.rand(2, 1, 200, 14, 4)
    for model, hw in ((cnn, (9, 1)), (caps, (10, 1))):
        assert tuple(model.trunk(x).shape[-2:]) == hw
        assert model(x).shape == (2, 3)
        assert model.hparams["patch"] == [14, 4]
        rebuilt = build_model(type(model).__name__.lower(), **model.hparams)
        assert rebuilt.n_parameters == model.n_parameters
    with pytest.raises(ValueError, match=r"expected \(batch, n_grids=1, n_times=200, 14, 4\)"):
        cnn(torch.rand(2, 1, 200, 6, 6))


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
def test_protocol_in_sequence_mode_equals_the_window_by_window_reference(name):
    seg = random_segments(n_samples=44)
    window, step = 24, 4
    model = build_model(name, n_grids=1, n_times=window, n_outputs=3, patch=PATCH, width=0.0625,
                        time_scale=0.06, seed=1)
    randomise_(model, seed=2)
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(3.0)  # random weights give near-constant predictions; spread them
    banks = make_mask_banks([0.0, 0.1, 0.5], n_train=2, n_test=3, seed=0, n_grids=1, size=PATCH)
    kwargs = dict(window_samples=window, step_samples=step, rates=[0.0, 0.1, 0.5], offsets="all")
    fast = evaluate_dropout(model, seg, banks, batch_size=5, **kwargs)
    with fast_paths(enabled=False):
        slow = evaluate_dropout_reference(model, seg, banks, **kwargs)
    cols = ["rate", "mask", "accuracy", "n_windows"]
    np.testing.assert_allclose(fast.per_mask[cols].to_numpy(), slow.per_mask[cols].to_numpy())
    for rate in slow.confusion:
        np.testing.assert_array_equal(fast.confusion[rate], slow.confusion[rate])
    assert fast.per_mask["n_windows"].iloc[0] == 3 * (1 + (44 - window) // step) * 3  # 3 shift offsets


def test_lda_paths_equal_the_window_by_window_loop():
    train = random_segments(per_class=2, n_samples=30, seed=1)
    test = random_segments(per_class=1, n_samples=30, seed=2)
    banks = make_mask_banks([0.0, 0.1, 0.25, 0.5, 0.75], n_train=2, n_test=4, seed=5, n_grids=1, size=PATCH)
    model = LDADecoder(n_grids=1, n_times=10, n_outputs=3, shrinkage=0.5, patch=PATCH)
    assert model.n_features == 14 * 4 * 5
    fit_lda(model, train, masks=None, offsets="all", window_samples=10, step_samples=5)
    geometry = {"window_samples": 10, "step_samples": 4, "offsets": "all"}
    loop = evaluate_dropout_reference(model, test, banks, **geometry)
    fast = evaluate_dropout_lda(model, test, banks, **geometry)
    generic = evaluate_dropout(model, test, banks, batch_size=5, **geometry)
    assert loop.per_mask["accuracy"].nunique() > 3, "the masks should change the accuracy"
    for result in (fast, generic):
        assert result.per_mask.equals(loop.per_mask)
        for rate, cm in loop.confusion.items():
            np.testing.assert_array_equal(result.confusion[rate], cm)


def test_zero_fault_with_oracle_zero_equals_evaluate_dropout(flex):
    _, _, segments, _ = flex
    prepared = prepare_subject(segments, high_hz=450.0)
    raw_test = segments.select_repetitions([2, 5])
    window, step = 200, 100
    model = build_model("cnn3d", n_grids=1, n_times=window, n_outputs=3, patch=PATCH, width=0.125,
                        time_scale=1000 / 2048, seed=0)
    banks = make_mask_banks([0.0, 0.25, 0.5], n_train=2, n_test=3, seed=1, n_grids=1, size=PATCH)
    rates = [0.0, 0.25, 0.5]
    ref = evaluate_dropout(model, prepared.test, banks, window_samples=window, step_samples=step,
                           rates=rates, offsets="all", batch_size=8)
    got = evaluate_faults(model, raw_test, prepared, banks, window_samples=window, step_samples=step,
                          faults=["zero"], rates=rates, offsets="all", handlings=["oracle-zero", "none"],
                          batch_size=8)
    for handling in ("oracle-zero", "none"):
        mine = got.per_mask[got.per_mask["handling"] == handling].reset_index(drop=True)
        assert list(mine["mask"]) == list(ref.per_mask["mask"])
        np.testing.assert_array_equal(mine["accuracy"].to_numpy(), ref.per_mask["accuracy"].to_numpy())
    # The other faults and the interpolation run on the 16x4 grid too.
    other = evaluate_faults(model, raw_test, prepared, banks, window_samples=window, step_samples=step,
                            faults=["flat", "powerline"], rates=[0.25], n_masks=1, offsets="center",
                            handlings=["none", "oracle-interpolate"], batch_size=8)
    assert np.isfinite(other.accuracy_table().to_numpy()).all()


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
def test_streaming_equals_offline_on_the_same_windows(name):
    cls = {"cnn3d": CNN3D, "capsnet3d": CapsNet3D}[name]
    model = randomise_(cls(n_grids=1, n_times=200, n_outputs=5, patch=PATCH, width=0.25, time_scale=0.5, seed=0), 1)
    rng = np.random.default_rng(0)
    mean = (0.2 * rng.standard_normal((1, 16, 4))).astype(np.float32)
    std = (0.5 + rng.random((1, 16, 4))).astype(np.float32)
    signal = 2.0 * rng.standard_normal((1, 200 + 8 * 10, 16, 4)) + 5.0
    dec = StreamingDecoder(model, fs=1000.0, mean=mean, std=std, high_hz=450.0, window_samples=200,
                           step_samples=10, offset=(2, 0))
    assert dec.offset == (2, 0) and dec.dropped.shape == (1, 14, 4)
    scores = []
    for start in range(0, signal.shape[1] - 9, 10):
        out = dec.push(signal[:, start : start + 10])
        if out is None:
            continue
        with torch.no_grad(), fast_paths(enabled=False):
            expected = model(torch.from_numpy(dec.window())[None])[0].numpy()
        np.testing.assert_allclose(out, expected, rtol=0, atol=1e-5)
        scores.append(out)
    assert len(scores) == 9 and np.std(scores, axis=0).max() > 1e-4
    # The window is the patch at the offset: a chunk of another grid shape is refused.
    assert dec.window().shape == (1, 200, 14, 4)
    with pytest.raises(ValueError, match=r"expected \(n_grids=1, n_samples, 16, 4\)"):
        dec.push(np.zeros((1, 10, 8, 8)))


def test_lda_streams_the_signed_patch_at_the_offset():
    # The streaming decoder's whole-window path (no cached trunk) on the 14x4 patch.
    model = LDADecoder(n_grids=1, n_times=50, n_outputs=3, patch=PATCH)
    rng = np.random.default_rng(3)
    model.set_fitted(rng.standard_normal((3, model.n_features)), rng.standard_normal(3),
                     0.5 + rng.random(model.n_features))
    mean = (0.2 * rng.standard_normal((1, 16, 4))).astype(np.float32)
    std = (0.5 + rng.random((1, 16, 4))).astype(np.float32)
    signal = 2.0 * rng.standard_normal((1, 50 + 5 * 10, 16, 4))
    dec = StreamingDecoder(model, fs=1000.0, mean=mean, std=std, high_hz=450.0, window_samples=50,
                           step_samples=10, offset=(1, 0))
    assert dec.offset == (1, 0) and dec.dropped.shape == (1, 14, 4)
    scores = []
    for start in range(0, signal.shape[1] - 9, 10):
        out = dec.push(signal[:, start : start + 10])
        if out is None:
            continue
        window = dec.window()
        assert window.shape == (1, 50, 14, 4) and window.min() < 0  # signed: the LDA's zero crossings
        with torch.no_grad():
            expected = model(torch.from_numpy(window)[None])[0].numpy()
        np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)
        scores.append(out)
    assert len(scores) == 6 and np.std(scores, axis=0).max() > 1e-4


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d", "lda"])
def test_a_saved_model_keeps_its_patch(tmp_path, name):
    from robustemg.models import load_model, save_model

    options = {} if name == "lda" else {"width": 0.0625, "time_scale": 0.5, "seed": 0}
    model = build_model(name, n_grids=1, n_times=200, n_outputs=3, patch=PATCH, **options)
    randomise_(model, 1)
    if name == "lda":  # fitted weights, so that the scores differ per class
        rng = np.random.default_rng(1)
        model.set_fitted(rng.standard_normal((3, model.n_features)), rng.standard_normal(3),
                         0.5 + rng.random(model.n_features))
    loaded = load_model(save_model(model, tmp_path / "m.pt"))
    assert type(loaded) is type(model) and loaded.patch == PATCH and loaded.hparams == model.hparams
    x = torch.rand(2, 1, 200, 14, 4)
    with torch.no_grad():
        expected = model.eval()(x).numpy()
        np.testing.assert_allclose(loaded.eval()(x).numpy(), expected, rtol=0, atol=0)
    assert np.ptp(expected, axis=-1).min() > 0


# ----------------------------------------------------------------------------- bad input


def _grid_file(tmp_path: Path, **changes) -> Path:
    settings = yaml.safe_load((REPO / "params" / "smoke_16x4.yaml").read_text())
    settings["data"]["folder"] = str(tmp_path / "data")
    for dotted, value in changes.items():
        section, key = dotted.split("__")
        settings.setdefault(section, {})[key] = value
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(settings))
    return path


def test_bad_geometry_settings_name_the_setting(tmp_path):
    from robustemg.experiment.config import ConfigError, load_grid

    grid = load_grid(_grid_file(tmp_path))  # the smoke file itself is sound
    assert len(grid.runs) == 6
    with pytest.raises(ConfigError, match=r"'augment.patch' = \[17, 4\]: the patch is larger than the 16x4 grid"):
        load_grid(_grid_file(tmp_path, augment__patch=[17, 4]))
    with pytest.raises(ConfigError, match=r"'augment.shifts' = \[\[3, 0\]\]: offsets \[\(3, 0\)\] leave the 16x4 grid"):
        load_grid(_grid_file(tmp_path, augment__shifts=[[3, 0]]))
    with pytest.raises(ConfigError, match=r"'augment.patch'.*\[rows, cols\]"):
        load_grid(_grid_file(tmp_path, augment__patch=[14]))


def test_banks_and_weights_of_another_geometry_are_refused(tmp_path):
    seg = random_segments(n_samples=44)
    model = build_model("cnn3d", n_grids=1, n_times=24, n_outputs=3, patch=PATCH, width=0.0625,
                        time_scale=0.06, seed=1)
    paper_banks = make_mask_banks([0.0, 0.1], n_train=2, n_test=3, seed=0, n_grids=1)  # 6x6 masks
    with pytest.raises(ValueError, match=r"mask banks of 6x6 masks \('augment.patch'\) do not fit the 16x4 grid"):
        evaluate_dropout(model, seg, paper_banks, window_samples=24, step_samples=4, rates=[0.1])
    other = make_mask_banks([0.1], n_train=2, n_test=3, seed=0, n_grids=1, size=(12, 4))
    with pytest.raises(ValueError, match=r"mask banks of 12x4 masks for a CNN3D built for 14x4 patches: both must follow 'augment.patch'"):
        evaluate_dropout(model, seg, other, window_samples=24, step_samples=4, rates=[0.1])
    two_grids = make_mask_banks([0.1], n_train=2, n_test=3, seed=0, size=PATCH)
    with pytest.raises(ValueError, match=r"mask banks of 2 grid\(s\) for test segments of 1"):
        evaluate_dropout(model, seg, two_grids, window_samples=24, step_samples=4, rates=[0.1])
    with pytest.raises(ValueError, match=r"for the patch \('augment.patch'\)"):
        SegmentDataset(seg, window_samples=24, step_samples=4, patch_size=PATCH, masks=paper_banks.train[0.1])
    with pytest.raises(ValueError, match=r"patch 9x9 \('augment.patch'\) does not fit in the 16x4 grid"):
        SegmentDataset(seg, window_samples=24, step_samples=4, patch_size=9)
    # A state dict of the paper's 6x6 model does not load into the 14x4 one: one line naming the patch.
    from robustemg.cli import UsageError
    from robustemg.cli.stream import _load_weights

    paper = build_model("cnn3d", n_grids=1, n_times=24, n_outputs=3, width=0.0625, time_scale=0.06, seed=1)
    with pytest.raises(UsageError, match=r"n_grids=1, patch 14x4 \('augment.patch'\)"):
        _load_weights(model, paper.state_dict(), "weights.pt")


# ----------------------------------------------------------------------------- the smoke grid


@pytest.mark.slow
def test_smoke_16x4_grid_runs_all_three_models_through_the_notebooks_and_the_summary(tmp_path, sqlite_store):
    from mlflow.tracking import MlflowClient

    from robustemg.experiment.config import load_grid
    from robustemg.orchestration.local import run_grid
    from robustemg.orchestration.summary import run_summary

    uri = sqlite_store(tmp_path / "mlflow.db")
    # One run per model, with the combined augmentation (masks and shift patches on the 16x4
    # array): the notebooks' plumbing for both augmentations is the smoke grid's test.
    grid = load_grid(_grid_file(tmp_path, grid__augmentation=["combined"]))
    report = run_grid(grid, tracking_uri=uri, output_root=tmp_path / "outputs", progress=False)
    assert [o.status for o in report.outcomes] == ["FINISHED"] * 3, report.outcomes
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(grid.name)
    children = [r for r in client.search_runs([experiment.experiment_id]) if "mlflow.parentRunId" in r.data.tags]
    assert sorted(r.data.tags["model"] for r in children) == ["capsnet3d", "cnn3d", "lda"]
    for run in children:
        assert run.data.tags["fs"] == "1000"
        for rate in (0, 10, 25, 50, 75):
            assert 0.0 <= run.data.metrics[f"acc_{rate}"] <= 1.0
    outcome = run_summary(grid, tracking_uri=uri, output_root=tmp_path / "summary")
    assert outcome.status == "FINISHED", outcome
    local = Path(client.download_artifacts(outcome.run_id, "", str(tmp_path / "summary_dl")))
    files = {p.name for p in local.rglob("*") if p.is_file()}
    for model in ("cnn3d", "capsnet3d", "lda"):
        assert f"{model}_accuracy.md" in files, files
