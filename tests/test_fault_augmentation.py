"""Training on realistic contact faults: the pool's faults, the items that read it, the settings."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import yaml

from robustemg.augmentation.masks import ring_counts
from robustemg.core.validation import ValidationError
from robustemg.experiment import run as R
from robustemg.experiment.config import ConfigError, load_grid, load_run_config
from robustemg.faults.augment import FaultAugmentSettings, build_fault_pool
from robustemg.faults.injection import FaultRanges, affected_channels
from robustemg.faults.protocol import recording_derivation

#: Drawn parameter -> the FaultRanges field it comes from (None: checked by hand below).
RANGE_OF = {
    "flat": {"offset_mv": "flat_offset_mv", "noise_mv": "flat_noise_mv"},
    "powerline": {"amplitude_mv": "powerline_mv", "harmonic3": "harmonic3", "harmonic5": "harmonic5",
                  "emg_gain": "emg_gain"},
    "intermittent": {"amplitude_mv": "powerline_mv", "harmonic3": "harmonic3", "harmonic5": "harmonic5",
                     "emg_gain": "emg_gain"},
    "saturation": {"tau_s": "saturation_tau_s", "onset_s": "saturation_onset_s", "target": None, "sign": None},
    "motion": {"amplitude_mv": "motion_mv", "rate_hz": "motion_rate_hz", "duration_s": "motion_duration_s"},
    "noise": {"snr_db": "noise_snr_db"},
    "bridge": {"partner": None},
}
#: Faults that change every channel they reach in every segment (motion bursts may miss a
#: short segment, an intermittent contact may stay good through it).
STEADY = ("flat", "powerline", "saturation", "noise", "bridge")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory, smoke_grid_file):
    """The smoke grid's CNN3D with ``faults+combined``, its run data and banks (one short load)."""
    path = smoke_grid_file(tmp_path_factory.mktemp("faultaug"))
    cfg = load_run_config(path, model="cnn3d", augmentation="faults+combined", subject=1,
                          overrides={"augment.faults.pool": 2})
    run = R.load_run_data(cfg)
    return path, cfg, run, R.make_banks(cfg, run.n_grids)


@pytest.fixture(scope="module")
def pool(smoke):
    _, cfg, run, _ = smoke
    return R.fault_pool(cfg, run, run.prepared.train)


def test_each_drawn_fault_lies_in_its_ranges_and_hits_exactly_its_contacts(smoke, pool):
    _, cfg, run, _ = smoke
    clean = run.prepared.train.emg
    ranges = FaultRanges()
    derivation = recording_derivation(cfg)
    assert derivation is not None  # the synthetic subject is differential: contacts reach two channels
    n_grids, rows, cols = clean.shape[1], *clean.shape[-2:]
    seen = set()
    for k in range(pool.n_slots):
        for s in range(pool.n_segments):
            name, rate, params = pool.fault[k, s], pool.rate[k, s], pool.params[k][s]
            seen.add(name)
            assert rate in (0.1, 0.25, 0.5, 0.75)
            for key, field in RANGE_OF[name].items():
                value = params[key]
                assert value.shape == (int(pool.contacts[k, s].sum()) if name != "bridge" else value.size,)
                if field is not None:
                    low, high = getattr(ranges, field)
                    assert np.all((value >= low) & (value <= high)), (name, key, value)
            if name == "saturation":
                low, high = ranges.saturation_target
                assert np.all((params["target"] >= low * ranges.range_mv) & (params["target"] <= high * ranges.range_mv))
                assert set(np.unique(params["sign"])) <= {-1.0, 1.0}
            contacts = pool.contacts[k, s]
            if name != "bridge":  # a bridge adds its partners to the drawn contacts
                per_grid = sum(ring_counts(rate, (rows, cols)))
                assert contacts.reshape(n_grids, -1).sum(axis=1).tolist() == [per_grid] * n_grids
                assert np.array_equal(contacts[0], contacts[1])  # mask_grids: shared
            # The channels the fault reaches: both channels of each contact, through the derivation.
            affected = affected_channels(contacts, derivation)
            assert np.array_equal(pool.affected[k, s], affected)
            assert affected.sum() > contacts.sum()
            changed = (pool.emg[pool.entry(k, s)] != clean[s]).any(axis=1)  # (G, rows, cols)
            assert not (changed & ~affected).any(), "a channel the fault does not reach changed"
            if name in STEADY:
                assert np.array_equal(changed, affected), name
    assert seen == {"flat", "powerline", "saturation", "motion", "noise", "intermittent", "bridge"}


def test_the_pool_is_reproducible_from_its_seed(smoke, pool):
    _, cfg, run, _ = smoke
    again = R.fault_pool(cfg, run, run.prepared.train)
    assert np.array_equal(again.emg, pool.emg) and np.array_equal(again.contacts, pool.contacts)
    assert np.array_equal(again.seeds, pool.seeds)
    other = R.fault_pool({**cfg, "augment": {**cfg["augment"], "faults": {**cfg["augment"]["faults"], "seed": 1}}},
                         run, run.prepared.train)
    assert not np.array_equal(other.emg, pool.emg)
    items = np.arange(5000)
    assert np.array_equal(pool.draw(3, items), again.draw(3, items))
    assert not np.array_equal(pool.draw(3, items), pool.draw(4, items))  # a fresh draw per epoch
    assert abs((pool.draw(0, items) >= 0).mean() - 0.5) < 0.03  # the default probability
    assert set(np.unique(pool.draw(0, items))) == {-1, 0, 1}


@pytest.mark.parametrize("mode", ["windows", "sequence", "span"])
def test_clean_items_are_the_clean_ones_bit_for_bit_and_faulted_ones_read_the_pool(smoke, pool, mode):
    from robustemg.augmentation.masks import training_masks
    from robustemg.training import datasets

    _, _, run, banks = smoke
    fit = run.prepared.train
    masks = training_masks("faults+combined", banks)
    kw = {"window_samples": run.window_samples, "step_samples": run.step_samples, "patch_size": run.patch,
          "masks": masks, "offsets": "all"}
    cls = {"windows": datasets.WindowDataset, "sequence": datasets.SegmentDataset,
           "span": datasets.SpanDataset}[mode]
    if mode == "span":
        kw["span_windows"] = 3
    with_faults, without = cls(fit, faults=pool, **kw), cls(fit, **kw)
    pool_ds = cls(replace(fit, emg=pool.emg[: fit.n_segments]), **{**kw, "masks": None})  # slot 0, unmasked
    idx = np.random.default_rng(0).choice(len(without), 400, replace=False)
    x, y = with_faults.get_batch(idx, epoch=2)
    x0, y0 = without.get_batch(idx, epoch=2)
    assert torch.equal(y, y0)
    slot = pool.draw(2, idx)
    clean = slot < 0
    assert 0 < clean.sum() < idx.size
    assert torch.equal(x[clean], x0[clean])
    # A faulted item is its segment's pool copy at its offset and window, with no zero mask.
    where = with_faults.decode(idx)
    hit = np.flatnonzero((slot == 0) & (where.copy > 0))
    assert hit.size
    ref = pool_ds.get_batch(pool_ds.encode(0, where.segment[hit], where.offset[hit], where.window[hit]))[0]
    assert torch.equal(x[hit], ref)
    assert not torch.equal(x[hit], x0[hit])


def _train_three_steps(cfg, run, banks):
    cfg = {**cfg, "train": {**cfg["train"], "epochs": 1, "max_batches_per_epoch": 3}}
    loader, _ = R.build_loaders(cfg, run, banks)
    loader.set_epoch(0)
    batches = [x for x, _ in loader]
    model = R.make_model(cfg, run)
    R.train_model(cfg, run, model, banks, progress=False)
    return batches, model.state_dict()


def test_faults_combined_with_probability_zero_trains_exactly_like_combined(smoke):
    path, _, run, banks = smoke
    combined = load_run_config(path, model="cnn3d", augmentation="combined", subject=1)
    zero = load_run_config(path, model="cnn3d", augmentation="faults+combined", subject=1,
                           overrides={"augment.faults.probability": 0})
    assert "faults" not in combined["augment"]  # only runs of a fault augmentation carry the section
    batches_c, weights_c = _train_three_steps(combined, run, banks)
    batches_z, weights_z = _train_three_steps(zero, run, banks)
    assert len(batches_c) == len(batches_z) == 3
    assert all(torch.equal(a, b) for a, b in zip(batches_c, batches_z, strict=True))
    assert weights_c.keys() == weights_z.keys()
    assert all(torch.equal(weights_c[k], weights_z[k]) for k in weights_c)
    # ... and with faults the batches differ (the test could fail).
    faulted = load_run_config(path, model="cnn3d", augmentation="faults+combined", subject=1)
    batches_f, _ = _train_three_steps(faulted, run, banks)
    assert not all(torch.equal(a, b) for a, b in zip(batches_c, batches_f, strict=True))


def test_held_out_types_are_never_drawn(smoke):
    _, cfg, run, _ = smoke
    faults = {**cfg["augment"]["faults"], "held_out": ["motion", "intermittent"], "pool": 1}
    pool = R.fault_pool({**cfg, "augment": {**cfg["augment"], "faults": faults}}, run, run.prepared.train)
    assert set(pool.fault.ravel()) == {"flat", "powerline", "saturation", "noise", "bridge"}


@pytest.mark.parametrize("section,key", [
    ({"types": ["flat", "wobble"]}, "'augment.faults.types[1]'"),
    ({"types": ["flat", "noise"], "weights": [0, 0]}, "'augment.faults.weights'"),
    ({"types": ["flat", "noise"], "weights": [1, 0], "held_out": ["flat"]}, "'augment.faults.weights'"),
    ({"types": ["flat", "noise"], "weights": [1]}, "'augment.faults.weights'"),
    ({"types": ["flat", "noise"], "weights": [1, -1]}, "'augment.faults.weights[1]'"),
    ({"types": ["flat", "noise"], "held_out": ["motion"]}, "'augment.faults.held_out[0]'"),
    ({"probability": 1.5}, "'augment.faults.probability'"),
    ({"rates": [0.0]}, "'augment.faults.rates[0]'"),
    ({"pool": 0}, "'augment.faults.pool'"),
    ({"colour": "red"}, "'augment.faults' has unknown key(s) ['colour']"),
    ({"ranges": {"motion_mv": [5, 1]}}, "'augment.faults.ranges'"),
])
def test_bad_fault_settings_name_the_key(section, key, tmp_path, smoke):
    with pytest.raises(ValidationError) as err:
        FaultAugmentSettings.from_config(section)
    assert key in str(err.value)
    # The grid file says the same, with its path.
    path, *_ = smoke
    settings = yaml.safe_load(path.read_text())
    settings["augment"]["faults"] = section
    settings["grid"]["augmentation"] = ["combined", "faults+combined"]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(settings))
    with pytest.raises(ConfigError) as err:
        load_grid(bad)
    assert key in str(err.value) and str(bad) in str(err.value)


def test_fault_settings_leave_other_runs_hashes_alone(smoke, tmp_path):
    from robustemg.experiment.config import config_hash

    path, *_ = smoke
    settings = yaml.safe_load(path.read_text())
    settings["grid"]["augmentation"] = ["combined", "faults+combined"]
    plain = tmp_path / "plain.yaml"
    plain.write_text(yaml.safe_dump(settings))
    settings["augment"]["faults"] = {"held_out": ["motion"]}
    held = tmp_path / "held.yaml"
    held.write_text(yaml.safe_dump(settings))
    a, b = load_grid(plain), load_grid(held)
    keys = {k.augmentation: k for k in a.runs}
    assert config_hash(a.run_config(keys["combined"])) == config_hash(b.run_config(keys["combined"]))
    assert config_hash(a.run_config(keys["faults+combined"])) != config_hash(b.run_config(keys["faults+combined"]))
    assert b.run_config(keys["faults+combined"])["augment"]["faults"]["held_out"] == ["motion"]


def test_build_fault_pool_refuses_mismatched_inputs(smoke):
    _, cfg, run, _ = smoke
    settings = FaultAugmentSettings.from_config(None)
    raw = run.prepared.train  # any Segments of the right shape: the checks come first
    with pytest.raises(ValueError, match="mask_grids"):
        build_fault_pool(raw, run.prepared.train.emg, settings, mean=run.prepared.mean, std=run.prepared.std,
                         filter_kwargs=run.prepared.filter_kwargs, rectified=True, mask_grids="both")
    with pytest.raises(ValueError, match="clean"):
        build_fault_pool(raw, run.prepared.train.emg[:, :1], settings, mean=run.prepared.mean,
                         std=run.prepared.std, filter_kwargs=run.prepared.filter_kwargs, rectified=True)


def test_fault_comparison_sets_the_augmentations_side_by_side():
    import pandas as pd

    from robustemg.report.faults import fault_comparison

    rows = []
    for aug, base in (("combined", 0.5), ("0", 0.2), ("faults+combined", 0.8), ("0.5", 0.4)):
        for fault in ("noise", "zero"):
            for rate in (0.25, 0.5):
                for handling in ("none", "detect-zero"):
                    for mask in range(2):
                        rows.append({"model": "cnn3d", "augmentation": aug, "subject": "s1", "fault": fault,
                                     "rate": rate, "handling": handling, "mask": mask,
                                     "accuracy": base + 0.1 * mask + (0.05 if fault == "zero" else 0)})
    per_mask = pd.DataFrame(rows)
    table = fault_comparison(per_mask, "cnn3d")
    assert list(table.index) == ["zero", "noise"]
    assert list(table.columns)[:3] == [(0.25, "none", "0"), (0.25, "none", "combined"),
                                       (0.25, "none", "faults+combined")]
    assert set(table.columns.get_level_values("augmentation")) == {"0", "combined", "faults+combined"}
    assert table.loc["noise", (0.5, "detect-zero", "faults+combined")] == pytest.approx(0.85)
    assert table.loc["zero", (0.25, "none", "0")] == pytest.approx(0.3)
    assert fault_comparison(per_mask, "capsnet3d").empty


def test_faults_alone_is_the_clean_copy_with_faulted_items(smoke):
    path, _, run, banks = smoke
    cfg = load_run_config(path, model="cnn3d", augmentation="faults", subject=1)
    loader, _ = R.build_loaders(cfg, run, banks)
    ds = loader.dataset
    assert ds.n_copies == 1 and not ds.masks.any() and ds.faults is not None
    idx = np.arange(min(len(ds), 300))
    x, _ = ds.get_batch(idx, epoch=0)
    clean = ds.faults.draw(0, idx) < 0
    assert 0 < clean.sum() < idx.size
    x0, _ = type(ds)(run.prepared.train, window_samples=run.window_samples, step_samples=run.step_samples,
                     patch_size=run.patch).get_batch(idx)
    assert torch.equal(x[clean], x0[clean]) and not torch.equal(x[~clean], x0[~clean])


def test_the_papers_tables_take_the_new_row_without_changes():
    import pandas as pd

    from robustemg.report import significance, tables

    rng = np.random.default_rng(0)
    rows = [{"model": "cnn3d", "augmentation": aug, "subject": "s1", "rate": rate, "mask": m,
             "accuracy": float(np.clip(0.8 - rate * (0.9 if aug == "0" else 0.4) + 0.02 * rng.standard_normal(), 0, 1)),
             "n_windows": 100}
            for aug in ("0", "combined", "faults+combined") for rate in (0.0, 0.1, 0.25, 0.5, 0.75)
            for m in range(6)]
    per_mask = pd.DataFrame(rows)
    acc = tables.accuracy_table(per_mask, "cnn3d")
    assert list(acc.index) == ["0% Augmentation", "Combined", "Faults+combined"]
    cmp = tables.paper_comparison(acc, "cnn3d")
    assert np.isnan(cmp.loc["Faults+combined", ("0%", "paper")])
    assert cmp.loc["Combined", ("0%", "paper")] == pytest.approx(0.747)
    report = significance.significance_report(per_mask, "cnn3d", unit="mask", test="mann-whitney")
    assert "Faults+combined" in report.table.index
