"""Span mode: k consecutive windows of one (segment, patch, mask) item per batch item.

k = 1 must be windows mode and k = all sequence mode (same batches, losses, gradients
and weights); an intermediate k must score exactly the windows a slow per-window
reference cuts from the raw segments; a resumed span-mode run must be exact.
"""

import numpy as np
import pytest
import torch

from robustemg.augmentation.masks import (
    OnlineMasks,
    make_mask_banks,
    parse_augmentation,
    training_masks,
)
from robustemg.data import Segments
from robustemg.experiment.config import ConfigError, load_run_config
from robustemg.models import build_model
from robustemg.training.datasets import (
    BatchLoader,
    SegmentDataset,
    SpanDataset,
    WindowDataset,
    span_starts,
)
from robustemg.training.trainer import TrainConfig, Trainer

torch.set_num_threads(1)

# 50 samples: 7 windows of 24 every 4 end at sample 48, so 2 trailing samples that
# sequence mode sees (and k = all must see too).
WINDOW, STEP, N_SAMPLES = 24, 4, 50
N_WINDOWS = 7


def segments(seed=0, n_classes=3, reps=(1, 3, 4)):
    rng = np.random.default_rng(seed)
    gestures = np.repeat(np.arange(n_classes), len(reps))
    emg = 0.6 * np.abs(rng.standard_normal((len(gestures), 2, N_SAMPLES, 8, 8)))
    for i, g in enumerate(gestures):
        emg[i, [[0], [1], [0, 1]][g % 3]] += 1.5
    return Segments(
        emg=emg.astype(np.float32),
        gesture=gestures.astype(np.int64),
        repetition=np.tile(reps, n_classes).astype(np.int64),
        fs=120.0,
        subject="t",
    )


def model(name, seed=0):
    options = {"width": 0.25, "batch_norm": True} if name == "cnn3d" else {"width": 0.0625}
    return build_model(name, n_grids=2, n_times=WINDOW, n_outputs=3, time_scale=0.06, seed=seed,
                       **options)


def copy_masks():
    banks = make_mask_banks([0.0, 0.1, 0.25, 0.5, 0.75], n_train=1, n_test=2, seed=0)
    return training_masks(parse_augmentation("combined"), banks)


def geometry():
    return {"window_samples": WINDOW, "step_samples": STEP}


# ---------------------------------------------------------------------- dataset


def test_span_starts_tile_the_windows_and_end_at_the_last():
    np.testing.assert_array_equal(span_starts(7, 1), np.arange(7))
    np.testing.assert_array_equal(span_starts(7, 3), [0, 3, 4])  # last span moved back
    np.testing.assert_array_equal(span_starts(8, 4), [0, 4])
    np.testing.assert_array_equal(span_starts(7, 7), [0])
    for bad in (0, 8, 2.0, True):
        with pytest.raises(ValueError, match="span_windows"):
            span_starts(7, bad)


@pytest.mark.parametrize("online", [False, True])
def test_one_window_spans_are_the_window_dataset(online):
    kwargs = {"online": OnlineMasks(seed=3)} if online else {"masks": copy_masks()}
    seg = segments()
    windows = WindowDataset(seg, **geometry(), **kwargs)
    spans = SpanDataset(seg, **geometry(), span_windows=1, **kwargs)
    assert len(spans) == len(windows) and spans.n_spans == N_WINDOWS
    for a, b in zip(BatchLoader(windows, 64, seed=2, max_batches=3),
                    BatchLoader(spans, 64, seed=2, max_batches=3), strict=True):
        torch.testing.assert_close(b[0], a[0], rtol=0, atol=0)
        torch.testing.assert_close(b[1], a[1][:, None], rtol=0, atol=0)


@pytest.mark.parametrize("online", [False, True])
def test_whole_segment_spans_are_the_segment_dataset(online):
    kwargs = {"online": OnlineMasks(seed=3)} if online else {"masks": copy_masks()}
    seg = segments()
    whole = SegmentDataset(seg, **geometry(), **kwargs)
    spans = SpanDataset(seg, **geometry(), span_windows=N_WINDOWS, **kwargs)
    assert len(spans) == len(whole) and spans.span_samples == N_SAMPLES
    for a, b in zip(BatchLoader(whole, 8, seed=2), BatchLoader(spans, 8, seed=2), strict=True):
        torch.testing.assert_close(b[0], a[0], rtol=0, atol=0)
        torch.testing.assert_close(b[1], a[1], rtol=0, atol=0)


def test_a_span_is_its_stretch_of_the_raw_segment_under_its_patch_and_mask():
    seg = segments()
    masks = copy_masks()
    ds = SpanDataset(seg, **geometry(), span_windows=3, masks=masks, offsets="all")
    assert ds.span_samples == 2 * STEP + WINDOW
    items = np.arange(len(ds))[::7]
    x, y = ds.get_batch(items)
    for n, item in enumerate(items):
        copy, rest = divmod(int(item), ds.n_segments * ds.n_offsets * ds.n_spans)
        segment, rest = divmod(rest, ds.n_offsets * ds.n_spans)
        offset, span = divmod(rest, ds.n_spans)
        first = [0, 3, 4][span] * STEP
        row, col = ds.offsets[offset]
        want = seg.emg[segment, :, first : first + ds.span_samples, row : row + 6, col : col + 6]
        want = want * ~masks[copy][:, None]  # (G, T, 6, 6) with dropped electrodes zeroed
        np.testing.assert_array_equal(x[n].numpy(), want)
        assert (y[n] == seg.gesture[segment]).all() and y.shape[1] == 3


# ---------------------------------------------------------------------- training


def trained(name, mode, dataset, batch_size, epochs=2, seed=1, span_windows=None, **extra):
    trainer = Trainer(model(name, seed=4),
                      TrainConfig(mode=mode, epochs=epochs, lr=3e-3, lr_decay=0.9, seed=seed,
                                  span_windows=span_windows, device="cpu"),
                      **geometry(), progress=False, **extra)
    trainer.fit(BatchLoader(dataset, batch_size, seed=seed, max_batches=3))
    return trainer


def assert_same_training(a, b):
    np.testing.assert_array_equal(a.history["train_loss"], b.history["train_loss"])
    np.testing.assert_array_equal(a.history["n_windows"], b.history["n_windows"])
    for key, value in a.model.state_dict().items():
        torch.testing.assert_close(b.model.state_dict()[key], value, rtol=0, atol=0, msg=key)


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
def test_span_mode_with_one_window_trains_as_windows_mode(name):
    seg, masks = segments(), copy_masks()
    windows = trained(name, "windows", WindowDataset(seg, **geometry(), masks=masks), 16)
    spans = trained(name, "span", SpanDataset(seg, **geometry(), span_windows=1, masks=masks), 16,
                    span_windows=1)
    assert_same_training(windows, spans)


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
def test_span_mode_with_all_windows_trains_as_sequence_mode(name):
    seg, masks = segments(), copy_masks()
    whole = trained(name, "sequence", SegmentDataset(seg, **geometry(), masks=masks), 4)
    spans = trained(name, "span",
                    SpanDataset(seg, **geometry(), span_windows=N_WINDOWS, masks=masks), 4,
                    span_windows=N_WINDOWS)
    assert_same_training(whole, spans)


def batch_loss_and_grads(net, x, y, score):
    net.zero_grad(set_to_none=True)
    scores = score(x)
    loss = net.loss(scores.reshape(-1, scores.shape[-1]), y.reshape(-1))
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in net.named_parameters()}


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
@pytest.mark.parametrize("k", [1, 3, N_WINDOWS])
def test_span_losses_and_gradients_match_a_per_window_reference(name, k):
    """Eval mode (no dropout, running batch-norm statistics), so windows are independent.

    The reference cuts each span's windows from the raw segments by hand and scores
    them one by one with ``forward``; span mode scores them with ``forward_windows``.
    """
    seg, masks = segments(), copy_masks()
    ds = SpanDataset(seg, **geometry(), span_windows=k, masks=masks)
    items = np.arange(len(ds))[5::11][:6]
    x, y = ds.get_batch(items)
    net = model(name)
    net.eval()
    loss, grads = batch_loss_and_grads(
        net, x, y, lambda x: net.forward_windows(x, WINDOW, STEP)
    )

    windows, labels = [], []
    for item in items:
        where = ds.decode([item])
        copy, segment, offset = int(where.copy[0]), int(where.segment[0]), int(where.offset[0])
        first = int(span_starts(N_WINDOWS, k)[int(where.window[0])])
        row, col = ds.offsets[offset]
        keep = torch.from_numpy(~masks[copy][:, None]).float()
        for w in range(first, first + k):
            raw = seg.emg[segment, :, w * STEP : w * STEP + WINDOW, row : row + 6, col : col + 6]
            windows.append(torch.from_numpy(raw.copy()) * keep)
            labels.append(int(seg.gesture[segment]))
    ref_loss, ref_grads = batch_loss_and_grads(
        net, torch.stack(windows), torch.tensor(labels), net
    )
    torch.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-6)
    for key, grad in ref_grads.items():
        torch.testing.assert_close(grads[key], grad, rtol=1e-4, atol=1e-6, msg=key)


def test_resume_in_span_mode_gives_the_uninterrupted_weights(tmp_path):
    """CapsNet dropout, shuffling, copy masks and lr decay all have to line up."""
    seg, masks = segments(seed=2), copy_masks()

    def loader():
        return BatchLoader(SpanDataset(seg, **geometry(), span_windows=3, masks=masks), 8, seed=1,
                           max_batches=2)

    def trainer(epochs, seed, ckpt=None):
        return Trainer(model("capsnet3d", seed=seed),
                       TrainConfig(mode="span", span_windows=3, epochs=epochs, lr=2e-3,
                                   lr_decay=0.8, seed=5),
                       **geometry(), checkpoint_path=ckpt, progress=False)

    full = trainer(4, 3)
    full.fit(loader())
    ckpt = tmp_path / "ckpt.pt"
    trainer(2, 3, ckpt).fit(loader())
    resumed = trainer(4, 99, ckpt)  # other init on purpose: the checkpoint must override it
    history = resumed.fit(loader())
    assert list(history["epoch"]) == [1, 2, 3, 4]
    assert_same_training(full, resumed)
    other_k = Trainer(model("capsnet3d"),
                      TrainConfig(mode="span", span_windows=2, epochs=5, lr=2e-3, lr_decay=0.8,
                                  seed=5),
                      **geometry(), checkpoint_path=ckpt, progress=False)
    with pytest.raises(ValueError, match="train.span_windows"):
        other_k.fit(loader())


# ---------------------------------------------------------------------- settings


def test_span_settings_are_checked():
    with pytest.raises(ValueError, match="span_windows"):
        TrainConfig(mode="span")
    with pytest.raises(ValueError, match="span_windows"):
        TrainConfig(mode="span", span_windows=0)
    TrainConfig(mode="windows", span_windows=None)  # ignored outside span mode
    trainer = Trainer(model("cnn3d"), TrainConfig(mode="span", span_windows=2, epochs=1),
                      **geometry(), progress=False)
    with pytest.raises(ValueError, match="span_windows=2"):
        trainer.fit(BatchLoader(SpanDataset(segments(), **geometry(), span_windows=3), 4))


def test_grid_span_mode_needs_span_windows_and_builds_span_batches(tmp_path):
    from robustemg.core.paths import repo_root
    from robustemg.experiment import run as experiment

    smoke = repo_root() / "params" / "smoke.yaml"
    with pytest.raises(ConfigError, match="span_windows"):
        load_run_config(smoke, model="cnn3d", augmentation="combined", subject=1,
                        overrides={"train.mode": "span"})
    with pytest.raises(ConfigError, match="span_windows"):
        load_run_config(smoke, model="cnn3d", augmentation="combined", subject=1,
                        overrides={"train.mode": "span", "train.span_windows": 0})
    cfg = load_run_config(
        smoke, model="cnn3d", augmentation="combined", subject=1,
        overrides={"train.mode": "span", "train.span_windows": 3, "data.folder": str(tmp_path)},
    )
    run = experiment.load_run_data(cfg)
    loader, _ = experiment.build_loaders(cfg, run, experiment.make_banks(cfg, run.n_grids))
    assert isinstance(loader.dataset, SpanDataset) and loader.dataset.span_windows == 3
    x, y = next(iter(loader))
    assert x.shape[2] == 2 * run.step_samples + run.window_samples and y.shape[1] == 3
