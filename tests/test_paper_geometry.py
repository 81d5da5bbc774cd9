"""At the paper's geometry (two 8x8 grids, 6x6 patches) nothing changes: pinned before the generalisation.

The values below were computed with the code before the electrode array
became data (branch ``geom``, before augment/datasets/models took a patch
shape): mask banks, online masks, shift offsets, dataset batches, model
weights, parameter counts and outputs. A change to any of them changes the
paper's numbers.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from robustemg.augmentation import masks as augment
from robustemg.augmentation.masks import TEST_RATES, OnlineMasks, make_mask_banks, training_masks
from robustemg.data import Segments
from robustemg.models import CNN3D, CapsNet3D
from robustemg.training import datasets


def digest(a) -> str:
    a = a.detach().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    blob = np.ascontiguousarray(a).tobytes() + str(a.shape).encode() + str(a.dtype).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


RATES = sorted(set(TEST_RATES) | {0.35})


def test_mask_banks_and_online_masks_are_pinned():
    assert make_mask_banks(RATES, 6, 30, 0).fingerprint() == (
        "2d7859924a399229a79b2ae879f5edb52e59ca5be935092bc9567e5762e457a4"
    )
    assert make_mask_banks(RATES, 6, 30, 3, mask_grids="independent").fingerprint() == (
        "5152334bac64e0d01019f00101137e1f959b33497b71be8e157307f4cbd06184"
    )
    assert make_mask_banks(RATES, 4, 10, 1, n_grids=1).fingerprint() == (
        "a04ee5444f67b06414bff21504a47911fd8f8ed0b56f3ade333379dec17b69e0"
    )
    assert digest(OnlineMasks(seed=5).masks(2, np.arange(40), 2)) == "207315848ab0fe92"
    assert digest(OnlineMasks(seed=5, mask_grids="independent").masks(2, np.arange(40), 2)) == "9f09af7556cd9f03"
    assert augment.ring_sizes(6) == (20, 12, 4)


def test_shift_offsets_are_the_papers_nine():
    nine = [(r, c) for r in range(3) for c in range(3)]
    assert augment.shift_offsets() == nine
    assert augment.resolve_offsets("all") == nine
    assert augment.center_offset() == (1, 1)
    assert augment.resolve_offsets("center") == [(1, 1)]


def _segments() -> Segments:
    rng = np.random.default_rng(0)
    emg = rng.standard_normal((3, 2, 60, 8, 8)).astype(np.float32)
    return Segments(emg, np.array([0, 1, 2]), np.array([1, 1, 1]), 2048.0, "s")


def test_dataset_batches_are_pinned():
    seg = _segments()
    masks = training_masks("combined", make_mask_banks(augment.TRAIN_RATES, 6, 30, 0))
    wd = datasets.WindowDataset(seg, 20, 10, masks=masks, offsets="all")
    assert len(wd) == 3375 and digest(wd.get_batch(np.arange(0, len(wd), 7))[0]) == "8117518fddeedb06"
    sd = datasets.SegmentDataset(seg, window_samples=20, step_samples=10, masks=masks, offsets="all")
    assert len(sd) == 675 and digest(sd.get_batch(np.arange(len(sd)))[0]) == "9a3805d3aae1cc6b"
    sp = datasets.SpanDataset(
        seg, window_samples=20, step_samples=10, span_windows=2, masks=None, offsets="all",
        online=OnlineMasks(seed=1),
    )
    assert len(sp) == 81 and digest(sp.get_batch(np.arange(0, len(sp), 3), epoch=4)[0]) == "18311fd252b41d1d"


PINNED_MODELS = {
    CNN3D: (
        1_411_961, "c45d97dd2f80897b",
        [0.10927794128656387, 0.08155959844589233, -0.11287105083465576, 0.03194716200232506,
         0.1090678945183754, 0.08155050873756409, -0.11251386255025864, 0.03173741698265076],
        [47699, [0.06869903951883316, -0.20666082203388214, -0.08716864883899689, -0.0025698423851281404,
                 -0.1165020540356636, 0.06934288144111633, -0.20586435496807098, -0.08729938417673111,
                 -0.0014317745808511972, -0.11624474823474884]],
    ),
    CapsNet3D: (
        9_450_640, "b4433beb093ef85f",
        [0.0001138448715209961, 0.00013601781392935663, 0.0001697540283203125, 0.00014543533325195312,
         0.00011146068572998047, 0.00015437602996826172, 0.0001849532127380371, 0.00013971328735351562],
        [165604, [0.017860233783721924, 0.019968869164586067, 0.014701128005981445, 0.015791594982147217,
                  0.017735004425048828, 0.01844721846282482, 0.02015232853591442, 0.013998269103467464,
                  0.016068220138549805, 0.017292439937591553]],
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("cls", [CNN3D, CapsNet3D], ids=["cnn3d", "capsnet3d"])
def test_paper_models_are_pinned(cls):
    n_params, weights, outputs, (small_params, small_outputs) = PINNED_MODELS[cls]
    x = torch.rand(2, 2, 410, 6, 6, generator=torch.Generator().manual_seed(7))
    model = cls(seed=0).eval()
    state = model.state_dict()
    assert model.n_parameters == n_params
    assert hashlib.sha256(b"".join(state[k].numpy().tobytes() for k in sorted(state))).hexdigest()[:16] == weights
    with torch.no_grad():
        y = model(x)
    # Same weights and input: the outputs agree to float32 rounding (BLAS may order sums differently).
    np.testing.assert_allclose(y[:, :4].reshape(-1).numpy(), outputs, rtol=1e-5, atol=1e-9)
    small = cls(seed=1, width=0.25, time_scale=0.5, n_times=205, n_outputs=5).eval()
    assert small.n_parameters == small_params
    with torch.no_grad():
        np.testing.assert_allclose(small(x[..., :205, :, :]).reshape(-1).numpy(), small_outputs, rtol=1e-5, atol=1e-9)
