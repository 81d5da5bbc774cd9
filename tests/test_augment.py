"""Dropout masks, mask banks, shift patches and augmentation specs against slow references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from robustemg.augmentation.masks import (
    AUGMENTATIONS,
    TEST_RATES,
    OnlineMasks,
    center_offset,
    expand_masks,
    make_mask_banks,
    n_distinct_masks,
    parse_augmentation,
    resolve_offsets,
    ring_counts,
    ring_masks,
    ring_sizes,
    shift_offsets,
    training_masks,
)

# ----------------------------------------------------------------------------- references


def peeled_rings(size: int) -> np.ndarray:
    """Ring of each electrode by peeling the square's border layer by layer (outer = 0)."""
    rings = np.full((size, size), -1)
    for layer in range((size + 1) // 2):
        lo, hi = layer, size - 1 - layer
        for r in range(lo, hi + 1):
            for c in range(lo, hi + 1):
                if rings[r, c] == -1 and (r in (lo, hi) or c in (lo, hi)):
                    rings[r, c] = layer
    assert (rings >= 0).all()
    return rings


def reference_counts(percent: int, size: int) -> tuple[int, ...]:
    """DESIGN.md's rule in integer arithmetic for rate = percent / 100."""
    rings = peeled_rings(size)
    sizes = [int((rings == k).sum()) for k in range(rings.max() + 1)]
    # round-half-up(percent * size^2 / 100) = floor((2 * percent * size^2 + 100) / 200)
    total = (2 * percent * size * size + 100) // 200
    counts = [percent * n // 100 for n in sizes]
    remainders = [percent * n % 100 for n in sizes]
    given = set()
    while sum(counts) < total:
        best = max(
            (k for k in range(len(sizes)) if k not in given), key=lambda k: (remainders[k], -k)
        )
        counts[best] += 1
        given.add(best)
    return tuple(counts)


def per_ring(mask: np.ndarray) -> tuple[int, ...]:
    rings = peeled_rings(mask.shape[-1])
    return tuple(int(mask[rings == k].sum()) for k in range(rings.max() + 1))


# ----------------------------------------------------------------------------- ring counts


def test_ring_sizes_match_peeled_rings():
    assert ring_sizes(6) == (20, 12, 4)
    for size in range(1, 10):
        rings = peeled_rings(size)
        assert ring_sizes(size) == tuple(int((rings == k).sum()) for k in range(rings.max() + 1))


def test_ring_counts_paper_values():
    assert ring_counts(0.0) == (0, 0, 0)
    assert ring_counts(0.1) == (2, 1, 1)
    assert ring_counts(0.25) == (5, 3, 1)
    assert ring_counts(0.5) == (10, 6, 2)
    assert ring_counts(0.75) == (15, 9, 3)


@pytest.mark.parametrize("size", [6, 5, 8])
def test_ring_counts_every_percent_against_reference(size):
    for percent in range(100):
        counts = ring_counts(percent / 100, size)
        assert counts == reference_counts(percent, size), (percent, size)
        assert sum(counts) == (2 * percent * size * size + 100) // 200


@pytest.mark.parametrize("rate", [-0.01, 1.0, 1.5, float("nan"), "half", None])
def test_ring_counts_rejects_rates_outside_unit_interval(rate):
    with pytest.raises(ValueError, match="rate"):
        ring_counts(rate)


def test_n_distinct_masks_by_enumeration():
    size = 4
    rings = peeled_rings(size)
    # every subset of the 16 electrodes, as one row of bits each
    every = (np.arange(2 ** (size * size))[:, None] >> np.arange(size * size)) & 1
    drops_per_ring = np.stack(
        [every[:, rings.ravel() == k].sum(axis=1) for k in range(rings.max() + 1)], axis=1
    )
    for percent in (0, 10, 25, 50, 75):
        want = np.asarray(reference_counts(percent, size))
        n_found = int((drops_per_ring == want).all(axis=1).sum())
        assert n_distinct_masks(percent / 100, size) == n_found


# ----------------------------------------------------------------------------- masks


def test_every_mask_has_the_ring_counts():
    rng = np.random.default_rng(7)
    for percent in range(100):
        rate = percent / 100
        want = reference_counts(percent, 6)
        single = ring_masks(rate, 1, rng)[0]
        assert single.shape == (6, 6) and single.dtype == bool
        assert per_ring(single) == want
        for mask in ring_masks(rate, 5, rng):
            assert per_ring(mask) == want


def test_masks_are_uniform_within_each_ring():
    masks = ring_masks(0.25, 4000, np.random.default_rng(11))
    rings = peeled_rings(6)
    for k, count in enumerate(ring_counts(0.25)):
        hits = masks[:, rings == k].sum(axis=0)  # drops per electrode of the ring
        assert hits.sum() == count * len(masks)
        assert stats.chisquare(hits).pvalue > 1e-3


# ----------------------------------------------------------------------------- banks


def keys(bank: np.ndarray) -> list[bytes]:
    return [m.tobytes() for m in bank]


@pytest.mark.parametrize("mask_grids", ["shared", "independent"])
def test_banks_distinct_disjoint_and_shaped(mask_grids):
    banks = make_mask_banks(TEST_RATES, n_train=6, n_test=30, seed=5, mask_grids=mask_grids)
    for rate in TEST_RATES:
        train, test = banks.train[rate], banks.test[rate]
        assert train.shape == (6, 2, 6, 6) and test.shape == (30, 2, 6, 6)
        assert train.dtype == bool and test.dtype == bool
        for mask in np.concatenate([train, test]):
            for grid in mask:
                assert per_ring(grid) == ring_counts(rate)
        if rate == 0.0:
            assert not train.any() and not test.any()
            continue
        assert len(set(keys(train))) == 6
        assert len(set(keys(test))) == 30
        assert not set(keys(train)) & set(keys(test))
        same_grids = all((m[0] == m[1]).all() for m in np.concatenate([train, test]))
        assert same_grids == (mask_grids == "shared")


def test_banks_deterministic_and_order_independent():
    full = make_mask_banks([0.1, 0.25, 0.5, 0.75], seed=3)
    again = make_mask_banks([0.1, 0.25, 0.5, 0.75], seed=3)
    reordered = make_mask_banks([0.75, 0.5, 0.1], seed=3)
    subset = make_mask_banks([0.25], seed=3)
    other = make_mask_banks([0.25], seed=4)
    for rate in reordered.train:
        for banks in (again, reordered):
            np.testing.assert_array_equal(full.train[rate], banks.train[rate])
            np.testing.assert_array_equal(full.test[rate], banks.test[rate])
    np.testing.assert_array_equal(full.train[0.25], subset.train[0.25])
    np.testing.assert_array_equal(full.test[0.25], subset.test[0.25])
    assert not np.array_equal(full.train[0.25], other.train[0.25])
    assert (
        full.fingerprint()
        == again.fingerprint()
        != make_mask_banks([0.1, 0.25, 0.5, 0.75]).fingerprint()
    )


def test_training_bank_does_not_depend_on_test_size():
    small = make_mask_banks([0.5], n_train=6, n_test=2, seed=1)
    large = make_mask_banks([0.5], n_train=6, n_test=40, seed=1)
    np.testing.assert_array_equal(small.train[0.5], large.train[0.5])
    np.testing.assert_array_equal(small.test[0.5], large.test[0.5][:2])


def test_banks_refuse_more_masks_than_exist():
    # size 2: one ring of 4 electrodes; 25 % drops one, so exactly 4 masks exist.
    assert n_distinct_masks(0.25, 2) == 4
    banks = make_mask_banks([0.25], n_train=2, n_test=2, seed=0, size=2)
    everything = np.concatenate([banks.train[0.25], banks.test[0.25]])[:, 0]
    assert sorted(keys(everything)) == sorted(keys(np.eye(4, dtype=bool).reshape(4, 2, 2)))
    with pytest.raises(ValueError, match="only 4 exist"):
        make_mask_banks([0.25], n_train=2, n_test=3, seed=0, size=2)
    # independent grids: 4 ** 2 = 16 distinct two-grid masks
    make_mask_banks([0.25], n_train=6, n_test=10, size=2, mask_grids="independent")
    with pytest.raises(ValueError, match="only 16 exist"):
        make_mask_banks([0.25], n_train=6, n_test=11, size=2, mask_grids="independent")


def test_banks_are_read_only_and_validate_arguments():
    banks = make_mask_banks([0.1], n_train=2, n_test=2)
    with pytest.raises(ValueError):
        banks.train[0.1][0, 0, 0, 0] = True
    with pytest.raises(ValueError, match="mask_grids"):
        make_mask_banks([0.1], mask_grids="both")
    with pytest.raises(ValueError, match="n_test"):
        make_mask_banks([0.1], n_test=-1)
    with pytest.raises(ValueError, match="rate"):
        make_mask_banks([1.0])


# ----------------------------------------------------------------------------- shift


def test_shift_offsets_row_major():
    assert shift_offsets() == [(r, c) for r in range(3) for c in range(3)]
    assert shift_offsets(8, 8) == [(0, 0)]
    assert center_offset() == (1, 1)
    assert resolve_offsets("center") == [(1, 1)]
    assert resolve_offsets("all") == shift_offsets()
    assert resolve_offsets([(2, 0)]) == [(2, 0)]
    with pytest.raises(ValueError, match=r"offsets \[\(3, 0\)\] leave the 8x8 grid with a 6x6 patch"):
        resolve_offsets([(3, 0)])
    with pytest.raises(ValueError, match="offsets"):
        resolve_offsets("corners")
    with pytest.raises(ValueError, match=r"patch 9x9 \('augment.patch'\) does not fit in the 8x8 grid"):
        shift_offsets(8, 9)


def test_expand_masks():
    bank = np.random.default_rng(2).random((4, 6, 6)) < 0.5
    wide = expand_masks(bank, 2)
    assert wide.shape == (4, 2, 6, 6) and wide.flags.c_contiguous
    np.testing.assert_array_equal(wide[:, 0], bank)
    np.testing.assert_array_equal(wide[:, 1], bank)
    two = np.random.default_rng(3).random((4, 2, 6, 6)) < 0.5
    np.testing.assert_array_equal(expand_masks(two, 2), two)
    with pytest.raises(ValueError, match="masks"):
        expand_masks(two, 3)
    with pytest.raises(ValueError, match="boolean"):
        expand_masks(two.astype(np.float32), 2)


# ----------------------------------------------------------------------------- specs


def test_parse_augmentation():
    assert [parse_augmentation(s).name for s in AUGMENTATIONS] == list(AUGMENTATIONS)
    assert parse_augmentation("0").mask_rates == ()
    assert parse_augmentation(0.5).mask_rates == (0.5,)
    assert parse_augmentation("0.50").name == "0.5"
    assert parse_augmentation(0).name == "0"
    assert parse_augmentation("combined").mask_rates == (0.1, 0.25, 0.5, 0.75)
    online = parse_augmentation("Online")
    assert online.online and online.online_rates == TEST_RATES and online.mask_rates == ()
    for bad in ("0.3", "all", 0.3, True, None):
        with pytest.raises(ValueError, match="'combined'"):
            parse_augmentation(bad)


def test_training_masks_copy_order():
    banks = make_mask_banks(TEST_RATES, seed=2)
    assert training_masks("0", banks).shape == (1, 2, 6, 6)
    assert not training_masks("online", banks).any()
    single = training_masks("0.25", banks)
    assert single.shape == (7, 2, 6, 6)
    assert not single[0].any()
    np.testing.assert_array_equal(single[1:], banks.train[0.25])
    combined = training_masks("combined", banks)
    assert combined.shape == (25, 2, 6, 6)
    np.testing.assert_array_equal(
        combined[1:], np.concatenate([banks.train[r] for r in (0.1, 0.25, 0.5, 0.75)])
    )
    with pytest.raises(ValueError, match="needs training masks"):
        training_masks("combined", make_mask_banks([0.1]))


# ----------------------------------------------------------------------------- online


def test_online_masks_deterministic_per_item():
    online = OnlineMasks(seed=9)
    items = np.arange(200)
    a = online.masks(3, items, 2)
    assert a.shape == (200, 2, 6, 6)
    np.testing.assert_array_equal(a, OnlineMasks(seed=9).masks(3, items, 2))
    # an item's mask does not depend on the batch it comes in
    np.testing.assert_array_equal(online.masks(3, [17], 2)[0], a[17])
    np.testing.assert_array_equal(online.masks(3, items[::-1], 2), a[::-1])
    assert not np.array_equal(online.masks(4, items, 2), a)
    assert not np.array_equal(OnlineMasks(seed=10).masks(3, items, 2), a)
    rates = np.asarray(online.rates)[online.rate_index(3, items)]
    for mask, rate in zip(a, rates, strict=True):
        assert (mask[0] == mask[1]).all()
        assert per_ring(mask[0]) == ring_counts(rate)


def test_online_masks_rates_uniform_and_independent_grids():
    online = OnlineMasks(seed=1, mask_grids="independent")
    items = np.arange(5000)
    picks = online.rate_index(0, items)
    assert stats.chisquare(np.bincount(picks, minlength=5)).pvalue > 1e-3
    masks = online.masks(0, items, 2)
    rates = np.asarray(online.rates)[picks]
    for mask, rate in zip(masks[:300], rates[:300], strict=True):
        assert per_ring(mask[0]) == per_ring(mask[1]) == ring_counts(rate)
    dropped = rates > 0
    assert (masks[dropped, 0] != masks[dropped, 1]).any(axis=(1, 2)).mean() > 0.9
    # within a ring every electrode is equally likely (rate 0.5 items, outer ring)
    rings = peeled_rings(6)
    half = masks[rates == 0.5, 0][:, rings == 0].sum(axis=0)
    assert stats.chisquare(half).pvalue > 1e-3


def test_online_masks_validate():
    with pytest.raises(ValueError, match="rate"):
        OnlineMasks(rates=(0.1, 1.2))
    with pytest.raises(ValueError, match="seed"):
        OnlineMasks(seed=-1)
    with pytest.raises(ValueError, match="epoch"):
        OnlineMasks().masks(-1, [0], 2)


def test_counter_hash_is_splitmix64_and_keys_nest_seed_epoch_item():
    from robustemg.augmentation.counter_hash import item_keys, mix64, unit_uniform

    # splitmix64's published first outputs from state 0 (state advanced by the golden increment).
    state = np.array([0, 0x9E3779B97F4A7C15, 2 * 0x9E3779B97F4A7C15 % 2**64], dtype=np.uint64)
    assert [hex(int(v)) for v in mix64(state)] == ["0xe220a8397b1dcdaf", "0x6e789e6aa1b965f4", "0x6c45d188009454f"]
    items = np.array([0, 1, 5], dtype=np.int64)
    by_hand = mix64(mix64(mix64(np.full(1, 7 ^ 3, dtype=np.uint64)) ^ np.uint64(2)) ^ items.astype(np.uint64))
    assert np.array_equal(item_keys(7, 2, items, salt=3), by_hand)
    assert not np.array_equal(item_keys(7, 2, items), item_keys(7, 2, items, salt=3))
    u = unit_uniform(np.array([0, 2**64 - 1], dtype=np.uint64))
    assert u[0] == 0.0 and u[1] == 1.0 - 2.0**-53
