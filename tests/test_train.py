"""The trainer: learns, resumes exactly, stops early, and both batch modes train."""

import numpy as np
import pytest
import torch

from robustemg.data import Segments
from robustemg.models import build_model
from robustemg.training.datasets import BatchLoader, SegmentDataset, WindowDataset
from robustemg.training.trainer import TrainConfig, Trainer

WINDOW, STEP, N_SAMPLES = 24, 4, 48


def patterned_segments(n_classes=3, reps=(1, 3, 4), seed=0, noise=0.6):
    """Rectified-looking data; class 0 lights grid 0, class 1 grid 1, class 2 both.

    The patterns are the same under every shift patch, so all offsets are learnable.
    """
    rng = np.random.default_rng(seed)
    gestures = np.repeat(np.arange(n_classes), len(reps))
    repetitions = np.tile(reps, n_classes)
    emg = noise * np.abs(rng.standard_normal((len(gestures), 2, N_SAMPLES, 8, 8)))
    lit = {0: [0], 1: [1], 2: [0, 1]}
    for i, g in enumerate(gestures):
        emg[i, lit[g % 3]] += 1.5
    return Segments(
        emg=emg.astype(np.float32),
        gesture=gestures.astype(np.int64),
        repetition=repetitions.astype(np.int64),
        fs=120.0,
        subject="t",
    )


#: The narrowest presets that train reliably here (a 1-filter first CNN layer dies).
WIDTH = {"cnn3d": 0.25, "capsnet3d": 0.0625}
LR = {"cnn3d": 1e-3, "capsnet3d": 3e-3}


def tiny_model(name="cnn3d", seed=0, n_outputs=3):
    return build_model(name, n_grids=2, n_times=WINDOW, n_outputs=n_outputs, width=WIDTH[name],
                       time_scale=0.06, seed=seed)


def segment_loader(segments, seed=0, batch_size=4, max_batches=None, masks=None):
    ds = SegmentDataset(segments, window_samples=WINDOW, step_samples=STEP, masks=masks, offsets="all")
    return BatchLoader(ds, batch_size, shuffle=True, seed=seed, max_batches=max_batches)


@pytest.mark.slow  # trains to accuracy
@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
def test_training_beats_chance_on_held_out_repetitions(name):
    train = patterned_segments(reps=(1, 3, 4), seed=0)
    test = patterned_segments(reps=(2, 5), seed=1)
    model = tiny_model(name)
    trainer = Trainer(model, TrainConfig(epochs=15, lr=LR[name], seed=0), window_samples=WINDOW,
                      step_samples=STEP, progress=False)
    history = trainer.fit(segment_loader(train))
    assert list(history["epoch"]) == list(range(1, 16))
    assert history["train_loss"].iloc[-1] < history["train_loss"].iloc[0]
    test_loader = BatchLoader(
        SegmentDataset(test, window_samples=WINDOW, step_samples=STEP, offsets="center"), 8, shuffle=False
    )
    acc = trainer.accuracy(test_loader)
    assert acc > 0.8, f"{name} reached only {acc:.2f} on held-out repetitions (chance 0.33)"


def test_windows_mode_trains_the_same_objective():
    train = patterned_segments(seed=0)
    ds = WindowDataset(train, window_samples=WINDOW, step_samples=STEP, offsets="all")
    loader = BatchLoader(ds, 16, shuffle=True, seed=0)
    trainer = Trainer(tiny_model(), TrainConfig(mode="windows", epochs=8, lr=1e-3),
                      window_samples=WINDOW, step_samples=STEP, progress=False)
    history = trainer.fit(loader)
    assert history["n_windows"].iloc[0] == len(ds)
    assert history["train_acc"].iloc[-1] > 0.8


def test_resume_from_checkpoint_gives_the_uninterrupted_weights(tmp_path):
    """Dropout (CapsNet's 0.5), shuffling, masks and lr decay all have to line up."""
    from robustemg.augmentation.masks import make_mask_banks, parse_augmentation, training_masks

    train = patterned_segments(seed=2)
    banks = make_mask_banks([0.0, 0.25], n_train=2, n_test=2, seed=0)
    masks = training_masks(parse_augmentation("0.25"), banks)
    cfg = dict(epochs=4, lr=2e-3, lr_decay=0.8, seed=5)

    full = Trainer(tiny_model("capsnet3d", seed=3), TrainConfig(**cfg), window_samples=WINDOW,
                   step_samples=STEP, progress=False)
    full.fit(segment_loader(train, seed=1, masks=masks, max_batches=2))

    ckpt = tmp_path / "ckpt.pt"
    first = Trainer(tiny_model("capsnet3d", seed=3), TrainConfig(**{**cfg, "epochs": 2}),
                    window_samples=WINDOW, step_samples=STEP, checkpoint_path=ckpt, progress=False)
    first.fit(segment_loader(train, seed=1, masks=masks, max_batches=2))
    # A fresh process: new model object (other init seed on purpose), new optimiser, same checkpoint.
    resumed = Trainer(tiny_model("capsnet3d", seed=99), TrainConfig(**cfg), window_samples=WINDOW,
                      step_samples=STEP, checkpoint_path=ckpt, progress=False)
    history = resumed.fit(segment_loader(train, seed=1, masks=masks, max_batches=2))

    assert list(history["epoch"]) == [1, 2, 3, 4]
    for key, value in full.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value, rtol=0, atol=0, msg=key)
    np.testing.assert_allclose(history["train_loss"], full.history["train_loss"])
    assert history["lr"].iloc[-1] == pytest.approx(2e-3 * 0.8**3)


def test_resume_refuses_a_checkpoint_of_other_settings(tmp_path):
    ckpt = tmp_path / "ckpt.pt"
    train = patterned_segments(seed=2)
    Trainer(tiny_model(), TrainConfig(epochs=1), window_samples=WINDOW, step_samples=STEP,
            checkpoint_path=ckpt, progress=False).fit(segment_loader(train, max_batches=1))
    other = Trainer(tiny_model(), TrainConfig(epochs=2, seed=1), window_samples=WINDOW,
                    step_samples=STEP, checkpoint_path=ckpt, progress=False)
    with pytest.raises(ValueError, match="train.seed"):
        other.fit(segment_loader(train, max_batches=1))


def test_early_stopping_restores_the_best_epoch():
    train = patterned_segments(reps=(1, 3), seed=0)
    val = patterned_segments(reps=(4,), seed=3)
    val_loader = BatchLoader(
        SegmentDataset(val, window_samples=WINDOW, step_samples=STEP, offsets="center"), 8, shuffle=False
    )
    seen = []
    trainer = Trainer(tiny_model(), TrainConfig(epochs=40, lr=5e-3, patience=2),
                      window_samples=WINDOW, step_samples=STEP, progress=False,
                      callbacks=[seen.append])
    history = trainer.fit(segment_loader(train), val_loader)
    assert len(seen) == len(history) < 40, "patience 2 should stop well before 40 epochs"
    best = history["val_acc"].max()
    assert trainer.accuracy(val_loader) == pytest.approx(best)
    assert history["val_acc"].iloc[-3:].max() <= best


def test_config_validation_and_missing_validation_loader():
    with pytest.raises(ValueError, match="mode"):
        TrainConfig(mode="frames")
    with pytest.raises(ValueError, match="epochs"):
        TrainConfig(epochs=0)
    trainer = Trainer(tiny_model(), TrainConfig(patience=2), window_samples=WINDOW,
                      step_samples=STEP, progress=False)
    with pytest.raises(ValueError, match="val_loader"):
        trainer.fit(segment_loader(patterned_segments()))
