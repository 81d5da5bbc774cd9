"""Lazy datasets and the batch loader against a slow, materialised reference."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from robustemg.augmentation.masks import OnlineMasks, shift_offsets
from robustemg.data import Segments
from robustemg.training.datasets import BatchLoader, SegmentDataset, WindowDataset

WINDOW, STEP = 10, 5  # 30 samples -> 5 windows


def tiny_segments(n_segments=3, n_samples=30, seed=0, **kwargs) -> Segments:
    rng = np.random.default_rng(seed)
    emg = rng.standard_normal((n_segments, 2, n_samples, 8, 8)).astype(np.float32)
    defaults = dict(
        emg=emg,
        gesture=rng.integers(0, 65, n_segments),
        repetition=np.ones(n_segments, dtype=np.int64),
        fs=100.0,
        subject="tiny",
    )
    return Segments(**{**defaults, **kwargs})


def tiny_masks(n_copies=3, seed=1) -> np.ndarray:
    masks = np.random.default_rng(seed).random((n_copies, 2, 6, 6)) < 0.4
    masks[0] = False  # copy 0 clean, as training_masks gives
    return masks


def masked_patch(emg_seg: np.ndarray, offset, mask: np.ndarray) -> np.ndarray:
    """emg_seg (G, T, 8, 8) -> (G, T, 6, 6) by an element loop over the grid."""
    r, c = offset
    out = np.empty((emg_seg.shape[0], emg_seg.shape[1], 6, 6), np.float32)
    for g, i, j in itertools.product(range(emg_seg.shape[0]), range(6), range(6)):
        out[g, :, i, j] = 0.0 if mask[g, i, j] else emg_seg[g, :, r + i, c + j]
    return out


def reference_windows(segments, masks, offsets):
    """Materialise every item in the documented order: copy, segment, offset, window."""
    n_win = 1 + (segments.n_samples - WINDOW) // STEP
    xs, ys = [], []
    for k, s, o, w in itertools.product(
        range(len(masks)), range(segments.n_segments), offsets, range(n_win)
    ):
        patch = masked_patch(segments.emg[s], o, masks[k])
        xs.append(patch[:, w * STEP : w * STEP + WINDOW])
        ys.append(segments.gesture[s])
    return np.stack(xs), np.asarray(ys)


def test_window_dataset_equals_materialised_reference():
    segments, masks = tiny_segments(), tiny_masks()
    ds = WindowDataset(segments, WINDOW, STEP, masks=masks)
    assert len(ds) == 3 * 3 * 9 * 5  # copies x segments x offsets x windows
    want_x, want_y = reference_windows(segments, masks, shift_offsets())
    x, y = ds.get_batch(np.arange(len(ds)))
    assert x.dtype == torch.float32 and y.dtype == torch.int64
    assert x.shape == (len(ds), 2, WINDOW, 6, 6)
    np.testing.assert_array_equal(x.numpy(), want_x)
    np.testing.assert_array_equal(y.numpy(), want_y)
    # single items and shuffled batches agree with the reference too
    for i in (0, 47, len(ds) - 1, -1):
        xi, yi = ds[i]
        np.testing.assert_array_equal(xi.numpy(), want_x[i])
        assert int(yi) == want_y[i]
    order = np.random.default_rng(0).permutation(len(ds))[:50]
    np.testing.assert_array_equal(ds.get_batch(order)[0].numpy(), want_x[order])
    # the prepared array is untouched by masking
    np.testing.assert_array_equal(segments.emg, tiny_segments().emg)


def test_center_and_explicit_offsets():
    segments, masks = tiny_segments(), tiny_masks(2)
    for offsets, resolved in (("center", [(1, 1)]), ([(2, 0), (0, 2)], [(2, 0), (0, 2)])):
        ds = WindowDataset(segments, WINDOW, STEP, masks=masks, offsets=offsets)
        assert len(ds) == 2 * 3 * len(resolved) * 5
        want_x, _ = reference_windows(segments, masks, resolved)
        np.testing.assert_array_equal(ds.get_batch(np.arange(len(ds)))[0].numpy(), want_x)


def test_segment_dataset_equals_materialised_reference():
    segments, masks = tiny_segments(), tiny_masks()
    ds = SegmentDataset(segments, masks=masks, window_samples=WINDOW, step_samples=STEP)
    assert len(ds) == 3 * 3 * 9
    x, y = ds.get_batch(np.arange(len(ds)))
    assert x.shape == (len(ds), 2, 30, 6, 6) and y.shape == (len(ds), 5)
    for i, (k, s, o) in enumerate(itertools.product(range(3), range(3), shift_offsets())):
        np.testing.assert_array_equal(x[i].numpy(), masked_patch(segments.emg[s], o, masks[k]))
        np.testing.assert_array_equal(y[i].numpy(), np.full(5, segments.gesture[s]))
    # a segment item holds exactly its windows' items of the window dataset
    windows = WindowDataset(segments, WINDOW, STEP, masks=masks)
    item = ds.encode(2, 1, 4)
    block = windows.get_batch(windows.encode(2, 1, 4, np.arange(5)))[0].numpy()
    for w in range(5):
        np.testing.assert_array_equal(
            ds[int(item)][0].numpy()[:, w * STEP : w * STEP + WINDOW], block[w]
        )


def test_decode_encode_round_trip_and_order():
    ds = WindowDataset(tiny_segments(), WINDOW, STEP, masks=tiny_masks(4))
    where = ds.decode(np.arange(len(ds)))
    want = np.array(list(itertools.product(range(4), range(3), range(9), range(5))))
    np.testing.assert_array_equal(np.stack(where, axis=1), want)
    np.testing.assert_array_equal(ds.encode(*where), np.arange(len(ds)))
    with pytest.raises(IndexError, match="out of range"):
        ds.get_batch([len(ds)])
    with pytest.raises(IndexError):
        ds.encode(4, 0, 0, 0)


def test_online_dataset_masks_per_item_and_epoch():
    segments = tiny_segments()
    online = OnlineMasks(seed=4)
    ds = WindowDataset(segments, WINDOW, STEP, online=online, offsets="center")
    assert len(ds) == 3 * 1 * 5
    items = np.arange(len(ds))
    clean_x, _ = reference_windows(segments, np.zeros((1, 2, 6, 6), bool), [(1, 1)])
    for epoch in (0, 1):
        masks = online.masks(epoch, items, 2)
        want = np.stack([np.where(masks[i][:, None], 0.0, clean_x[i]) for i in items])
        np.testing.assert_array_equal(ds.get_batch(items, epoch=epoch)[0].numpy(), want)
        ds.set_epoch(epoch)
        np.testing.assert_array_equal(ds[5][0].numpy(), want[5])
    assert not np.array_equal(ds.get_batch(items, epoch=0)[0], ds.get_batch(items, epoch=1)[0])
    with pytest.raises(ValueError, match="online masks replace"):
        WindowDataset(segments, WINDOW, STEP, online=online, masks=tiny_masks())
    # one clean copy (what training_masks gives for "online") is accepted
    WindowDataset(segments, WINDOW, STEP, online=online, masks=np.zeros((1, 2, 6, 6), bool))


def test_datasets_reject_unprepared_segments():
    with pytest.raises(ValueError, match="context_samples"):
        WindowDataset(tiny_segments(context_samples=2), WINDOW, STEP)
    seg = tiny_segments()
    with pytest.raises(ValueError, match="float32"):
        WindowDataset(seg.with_emg(seg.emg.astype(np.float64)), WINDOW, STEP)
    with pytest.raises(ValueError, match="holds no window"):
        WindowDataset(seg, 31, STEP)
    with pytest.raises(ValueError, match="masks"):
        WindowDataset(seg, WINDOW, STEP, masks=np.zeros((2, 3, 6, 6), bool))


def test_no_per_item_storage():
    segments = tiny_segments(n_segments=4, n_samples=200)
    ds = WindowDataset(segments, WINDOW, STEP, masks=tiny_masks(25))
    assert len(ds) == 25 * 4 * 9 * 39
    assert np.shares_memory(ds._view, segments.emg)
    own = sum(
        v.nbytes for v in vars(ds).values() if isinstance(v, np.ndarray) and v is not ds._view
    )
    assert own < 4096, own  # masks and offsets only, nothing per item


def test_loader_epoch_is_a_permutation_and_reproducible():
    ds = WindowDataset(tiny_segments(), WINDOW, STEP, masks=tiny_masks())
    loader = BatchLoader(ds, 32, seed=3)
    assert len(loader) == -(-len(ds) // 32)
    loader.set_epoch(2)
    order = loader.indices()
    assert sorted(order.tolist()) == list(range(len(ds)))
    batches = list(loader)
    assert len(batches) == len(loader) and batches[-1][0].shape[0] == len(ds) % 32
    np.testing.assert_array_equal(
        torch.cat([b[1] for b in batches]).numpy(), ds.get_batch(order)[1].numpy()
    )
    again = BatchLoader(ds, 32, seed=3)
    again.set_epoch(2)
    np.testing.assert_array_equal(again.indices(), order)
    for (xa, ya), (xb, yb) in zip(again, batches, strict=True):
        assert torch.equal(xa, xb) and torch.equal(ya, yb)
    again.set_epoch(3)
    assert not np.array_equal(again.indices(), order)
    assert not np.array_equal(
        BatchLoader(ds, 32, seed=4).indices(), BatchLoader(ds, 32, seed=3).indices()
    )


def test_loader_caps_drop_last_and_plain_order():
    ds = WindowDataset(tiny_segments(), WINDOW, STEP, masks=tiny_masks())  # 405 items
    capped = BatchLoader(ds, 16, seed=0, max_batches=5)
    assert len(capped) == 5
    picked = capped.indices()
    assert picked.size == 80 and np.unique(picked).size == 80  # without replacement
    assert [b[0].shape[0] for b in capped] == [16] * 5
    tiny_cap = BatchLoader(ds, 2, seed=0, max_batches=2)  # 4 of 405: the sparse sampler
    assert np.unique(tiny_cap.indices()).size == 4
    dropped = BatchLoader(ds, 100, drop_last=True)
    assert len(dropped) == 4 and all(b[0].shape[0] == 100 for b in dropped)
    plain = BatchLoader(ds, 100, shuffle=False)
    np.testing.assert_array_equal(plain.indices(), np.arange(len(ds)))
    with pytest.raises(ValueError, match="batch_size"):
        BatchLoader(ds, 0)
    with pytest.raises(ValueError, match="max_batches"):
        BatchLoader(ds, 4, max_batches=0)


def test_loader_drives_online_masks_through_set_epoch():
    ds = SegmentDataset(
        tiny_segments(), online=OnlineMasks(seed=2), window_samples=WINDOW, step_samples=STEP
    )
    loader = BatchLoader(ds, 8, seed=1)
    loader.set_epoch(5)
    assert ds.epoch == 5
    x, _ = next(iter(loader))
    np.testing.assert_array_equal(x.numpy(), ds.get_batch(loader.indices()[:8], epoch=5)[0].numpy())
