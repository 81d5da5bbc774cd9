"""CNN3D and CapsNet3D: sizes, one-pass windows vs the per-window loop, checks, seeds, fitting."""

from __future__ import annotations

import functools
import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from model_helpers import randomise_
from robustemg.models import (
    CNN3D,
    MODELS,
    CapsNet3D,
    build_model,
    fast_paths,
    margin_loss,
    time_scale_for,
)
from robustemg.models.base import Dropout

# Small presets: 1024 Hz-like (time_scale 0.5) at reduced width, and a tiny one for fitting.
CNN_SMALL = dict(n_grids=2, n_times=205, n_outputs=12, width=0.25, time_scale=0.5)
CAPS_SMALL = dict(n_grids=2, n_times=205, n_outputs=12, width=0.25, time_scale=0.5)


@functools.cache
def cached_model(cls, frozen_config: tuple, seed: int = 0):
    """Build each eval-only model once per session: paper sizes take a second to initialise."""
    return cls(**dict(frozen_config), seed=seed)


def half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


def conv_params(c_in: int, c_out: int, kernel: tuple[int, ...]) -> int:
    return c_in * c_out * math.prod(kernel) + c_out


def cnn_count(n_grids, n_times, n_outputs, width, time_scale) -> int:
    """Parameters of CNN3D from its layer sizes, counted by hand."""
    filters = [max(1, half_up(f * width)) for f in (8, 16, 32, 64, 128)]
    kernels = [max(1, half_up(k * time_scale)) for k in (100, 100, 100, 100, 4)]
    dense = [max(1, half_up(d * width)) for d in (128, 96)]
    total, c_in, times = 0, n_grids, n_times
    for c_out, k in zip(filters, kernels, strict=True):
        total += conv_params(c_in, c_out, (k, 2, 2))
        c_in, times = c_out, times - k + 1
    flat = c_in * times * 1 * 1  # 6x6 -> 1x1 after five 2x2 valid convs
    total += flat * dense[0] + dense[0] + dense[0] * dense[1] + dense[1]
    total += dense[1] * n_outputs + n_outputs
    return total


def caps_count(n_grids, n_times, n_outputs, width, time_scale) -> int:
    """Parameters of CapsNet3D from its layer sizes, counted by hand."""
    filters = [max(1, half_up(f * width)) for f in (128, 128, 256, 256)]
    dilations = [max(1, half_up(d * time_scale)) for d in (1, 4, 16, 64)]
    total, c_in, times = 0, n_grids, n_times
    for c_out, d in zip(filters, dilations, strict=True):
        total += conv_params(c_in, c_out, (3, 2, 2)) + 2 * c_out  # conv + batch norm
        c_in, times = c_out, times - 2 * d
    caps_channels = max(1, half_up(4 * width))
    total += conv_params(c_in, caps_channels * 8, (3, 1, 1))
    times = (times - 3) // 2 + 1
    n_in = caps_channels * times * 2 * 2  # 6x6 -> 2x2 after four 2x2 valid convs
    total += n_outputs * n_in * 8 * 8 + n_outputs * n_in  # W and b
    return total


@pytest.mark.parametrize(
    "cls, count, config",
    [
        (CNN3D, cnn_count, dict(n_grids=2, n_times=410, n_outputs=65, width=1.0, time_scale=1.0)),
        (CNN3D, cnn_count, CNN_SMALL),
        (CNN3D, cnn_count, dict(n_grids=1, n_times=50, n_outputs=3, width=0.05, time_scale=0.1)),
        (
            CapsNet3D,
            caps_count,
            dict(n_grids=2, n_times=410, n_outputs=65, width=1.0, time_scale=1.0),
        ),
        (CapsNet3D, caps_count, CAPS_SMALL),
        (
            CapsNet3D,
            caps_count,
            dict(n_grids=3, n_times=40, n_outputs=5, width=0.1, time_scale=0.2),
        ),
    ],
)
def test_parameter_count_by_hand(cls, count, config):
    model = cached_model(cls, tuple(config.items()))
    assert model.n_parameters == count(**config)


def test_paper_sizes_and_geometry():
    cnn, caps = cached_model(CNN3D, ()), cached_model(CapsNet3D, ())
    assert cnn.n_parameters == 1_411_961 and caps.n_parameters == 9_450_640  # the docstrings
    assert (cnn.min_times, cnn.feature_times, cnn.trunk_stride) == (400, 11, 1)
    assert (caps.min_times, caps.feature_times, caps.trunk_stride) == (173, 119, 2)
    assert caps.n_primary_capsules == 4 * 119 * 2 * 2
    # The scoring layers are wired to the trunk's sizes: every primary capsule routes to
    # the 65 class capsules; CNN3D's last dense layer maps the 96 hidden units to 65.
    fc = caps.final_layer
    assert (fc.n_in, fc.d_in, fc.n_out, fc.d_out) == (4 * 119 * 2 * 2, 8, 65, 8)
    assert (cnn.final_layer.in_features, cnn.final_layer.out_features) == (96, 65)


def test_time_scale_and_width_rounding():
    assert time_scale_for(1024) == 0.5 and time_scale_for(4096, reference_fs=2048) == 2.0
    with pytest.raises(ValueError, match="fs"):
        time_scale_for(0)
    cnn = CNN3D(n_times=205, time_scale=0.5, width=0.25, seed=0)
    assert cnn.kernel_times == (50, 50, 50, 50, 2) and cnn.filters == (2, 4, 8, 16, 32)
    assert cnn.dense == (32, 24) and cnn.min_times == 4 * 49 + 1 + 1
    caps = CapsNet3D(n_times=205, time_scale=0.5, width=0.25, seed=0)
    assert caps.dilations == (1, 2, 8, 32) and caps.filters == (32, 32, 64, 64)
    assert caps.primary_channels == 1 and caps.min_times == 2 * (1 + 2 + 8 + 32) + 1 + 2
    # Receptive field in seconds about the paper's: 400/2048 vs 198/1024 s, 173/2048 vs 89/1024 s.
    assert abs(cnn.min_times / 1024 - 400 / 2048) < 0.01
    assert abs(caps.min_times / 1024 - 173 / 2048) < 0.01
    tiny = CNN3D(n_times=5, width=0.01, time_scale=0.01, seed=0)
    assert tiny.filters == (1,) * 5 and tiny.kernel_times == (1,) * 5 and tiny.dense == (1, 1)


def test_min_times_is_the_receptive_field():
    for cls, config in ((CNN3D, CNN_SMALL), (CapsNet3D, CAPS_SMALL)):
        probe = cls(**config, seed=0)
        model = cls(**{**config, "n_times": probe.min_times}, seed=0)
        assert model.feature_times == 1
        with pytest.raises(ValueError, match=f"min_times={probe.min_times}"):
            cls(**{**config, "n_times": probe.min_times - 1}, seed=0)


def test_capsnet_block_order_and_walkable_trunk():
    caps = CapsNet3D(**CAPS_SMALL, seed=0)
    names = [name for name, _ in caps.features.named_children()]
    assert names == ["block1", "block2", "block3", "block4", "primary_caps"]
    for block in list(caps.features)[:4]:
        assert [type(m) for m in block] == [nn.Conv3d, nn.ReLU, Dropout, nn.BatchNorm3d]
        assert block[2].p == 0.5
    assert [c.dilation[0] for c in caps.trunk_convs()] == [1, 2, 8, 32, 1]
    assert caps.features.primary_caps.stride == (2, 1, 1)
    cnn = CNN3D(**CNN_SMALL, drop_prob=0.2, seed=0)
    assert [type(m) for m in cnn.features.block1] == [nn.Conv3d, nn.ReLU, Dropout]
    assert [type(m) for m in CNN3D(**CNN_SMALL, seed=0).features.block1][-1] is nn.Identity


def per_window_loop(model, x_seq, window_samples, step_samples):
    """Reference: ``forward`` on each window, one at a time, through PyTorch's own modules."""
    outputs = []
    with fast_paths(enabled=False):
        for start in range(0, x_seq.shape[2] - window_samples + 1, step_samples):
            outputs.append(model(x_seq[:, :, start : start + window_samples]))
    return torch.stack(outputs, dim=1)  # (batch, n_windows, n_outputs)


@pytest.mark.parametrize(
    "cls, config, n_samples, step_samples",
    [
        (CNN3D, CNN_SMALL, 240, 10),
        (CNN3D, CNN_SMALL, 236, 7),  # windows do not reach the segment end
        (CNN3D, CNN_SMALL, 205, 3),  # a single window
        (CNN3D, {**CNN_SMALL, "n_grids": 1, "drop_prob": 0.3}, 230, 1),
        (CapsNet3D, CAPS_SMALL, 240, 10),
        (CapsNet3D, CAPS_SMALL, 231, 2),  # odd leftover: one trunk slice more than windows
        (CapsNet3D, CAPS_SMALL, 250, 4),
        (CapsNet3D, {**CAPS_SMALL, "n_times": 120, "time_scale": 0.3}, 150, 6),
        (CNN3D, {}, 450, 20),  # paper size
        (CNN3D, {}, 427, 13),
        (CapsNet3D, {}, 441, 10),
        (CapsNet3D, {}, 418, 2),
    ],
)
def test_forward_windows_equals_per_window_loop(cls, config, n_samples, step_samples):
    model = randomise_(cached_model(cls, tuple(config.items()), seed=3), seed=4)
    gen = torch.Generator().manual_seed(5)
    x_seq = torch.rand(2 if config else 1, model.n_grids, n_samples, 6, 6, generator=gen)
    with torch.no_grad():
        fast = model.forward_windows(x_seq, model.n_times, step_samples)
        slow = per_window_loop(model, x_seq, model.n_times, step_samples)
    n_win = 1 + (n_samples - model.n_times) // step_samples
    assert fast.shape == slow.shape == (x_seq.shape[0], n_win, model.n_outputs)
    assert slow.std() > 1e-2  # the comparison is not between near-zero outputs
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-5)


def test_forward_windows_trains():
    for cls, config in ((CNN3D, {**CNN_SMALL, "drop_prob": 0.2}), (CapsNet3D, CAPS_SMALL)):
        model = cls(**config, seed=0).train()
        x_seq = torch.rand(2, 2, 225, 6, 6, generator=torch.Generator().manual_seed(0))
        scores = model.forward_windows(x_seq, 205, 10)
        loss = model.loss(scores, torch.tensor([[1] * 3, [2] * 3]))
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_output_shapes_and_scores():
    x = torch.rand(3, 2, 205, 6, 6, generator=torch.Generator().manual_seed(0))
    cnn, caps = CNN3D(**CNN_SMALL, seed=0).eval(), CapsNet3D(**CAPS_SMALL, seed=0).eval()
    assert cnn(x).shape == (3, 12)
    lengths = caps(x)
    assert lengths.shape == (3, 12) and (lengths >= 0).all() and (lengths < 1).all()
    features = caps.trunk(x)
    assert features.shape == (3, 8, caps.feature_times, 2, 2)
    torch.testing.assert_close(caps.head(features), lengths, rtol=0, atol=0)
    assert caps.output_capsules(features).shape == (3, 12, 8)


def test_losses_and_predict():
    gen = torch.Generator().manual_seed(1)
    cnn, caps = CNN3D(**CNN_SMALL, seed=0), CapsNet3D(**CAPS_SMALL, seed=0)
    scores = torch.randn(4, 5, 12, generator=gen)  # (batch, windows, classes)
    target = torch.randint(0, 12, (4, 5), generator=gen)
    by_hand = (
        -sum(F.log_softmax(scores[b, w], dim=0)[target[b, w]] for b in range(4) for w in range(5))
        / 20
    )
    assert cnn.loss(scores, target).item() == pytest.approx(by_hand.item(), rel=1e-6)
    lengths = torch.rand(4, 12, generator=gen)
    assert torch.equal(caps.loss(lengths, target[:, 0]), margin_loss(lengths, target[:, 0]))
    assert torch.equal(cnn.predict(scores), scores.argmax(-1))
    with pytest.raises(ValueError, match=r"n_outputs=12"):
        cnn.loss(torch.zeros(4, 11), target[:, 0])


@pytest.mark.parametrize("cls, config", [(CNN3D, CNN_SMALL), (CapsNet3D, CAPS_SMALL)])
def test_bad_inputs_raise(cls, config):
    model = cls(**config, seed=0)
    good = torch.zeros(1, 2, 205, 6, 6)
    for bad in (
        torch.zeros(1, 3, 205, 6, 6),
        torch.zeros(1, 2, 206, 6, 6),
        torch.zeros(1, 2, 205, 8, 8),
        torch.zeros(2, 205, 6, 6),
    ):
        with pytest.raises(ValueError, match=r"expected \(batch, n_grids=2, n_times=205, 6, 6\)"):
            model(bad)
    with pytest.raises(ValueError, match=f"min_times={model.min_times}"):
        model(torch.zeros(1, 2, model.min_times - 1, 6, 6))
    with pytest.raises(ValueError, match="floating"):
        model(good.long())
    with pytest.raises(ValueError, match=r"window_samples=204.*n_times=205"):
        model.forward_windows(good, 204, 10)
    with pytest.raises(ValueError, match=r"\(1, 2, 204, 6, 6\).*n_samples>=n_times=205"):
        model.forward_windows(torch.zeros(1, 2, 204, 6, 6), 205, 10)
    with pytest.raises(ValueError, match="step_samples must be an int >= 1, got 0"):
        model.forward_windows(good, 205, 0)


def test_capsnet_odd_step_raises():
    caps = CapsNet3D(**CAPS_SMALL, seed=0)
    with pytest.raises(ValueError, match=r"step_samples=5.*multiple of 2"):
        caps.forward_windows(torch.zeros(1, 2, 230, 6, 6), 205, 5)
    CNN3D(**CNN_SMALL, seed=0).forward_windows(torch.zeros(1, 2, 230, 6, 6), 205, 5)  # fine


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_grids=0), "n_grids must be an int >= 1, got 0"),
        (dict(n_outputs=2.5), "n_outputs must be an int >= 1, got 2.5"),
        (dict(width=0), "width must be a finite number > 0, got 0"),
        (dict(time_scale=float("nan")), "time_scale"),
        (dict(drop_prob=1.0), r"drop_prob must be a number in \[0, 1\), got 1.0"),
        (dict(seed=-1), "seed must be an int >= 0, got -1"),
        (dict(activation=nn.ReLU()), "activation must be a module class"),
    ],
)
@pytest.mark.parametrize("name", sorted(MODELS))
def test_bad_arguments_raise(name, kwargs, match):
    with pytest.raises(ValueError, match=match):
        build_model(name, **{**CNN_SMALL, **kwargs})


@pytest.mark.parametrize("name", sorted(MODELS))
def test_hparams_rebuild_and_activation_names(name):
    model = build_model(name, **CNN_SMALL, activation="ELU", seed=3)
    assert isinstance(model.features.block1[1], nn.ELU)
    twin = build_model(name, **model.hparams)
    assert twin.hparams == model.hparams and model.hparams["activation"] == "ELU"
    for key, value in model.state_dict().items():
        assert torch.equal(value, twin.state_dict()[key]), key
    with pytest.raises(ValueError, match="'Relu' is not a module class of torch.nn"):
        build_model(name, **CNN_SMALL, activation="Relu")


def test_build_model_and_registry():
    assert MODELS == {"cnn3d": CNN3D, "capsnet3d": CapsNet3D}
    assert isinstance(build_model("capsnet3d", **CAPS_SMALL, seed=0), CapsNet3D)
    with pytest.raises(ValueError, match=r"'resnet'.*\['capsnet3d', 'cnn3d', 'lda'\]"):  # every decoder builds by name
        build_model("resnet")


@pytest.mark.parametrize("cls, config", [(CNN3D, CNN_SMALL), (CapsNet3D, CAPS_SMALL)])
def test_seed_determinism_without_global_rng(cls, config):
    rng_state = torch.random.get_rng_state()
    a, b, c = cls(**config, seed=7), cls(**config, seed=7), cls(**config, seed=8)
    assert torch.equal(torch.random.get_rng_state(), rng_state)  # global RNG untouched
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    assert any(
        not torch.equal(value, c.state_dict()[key])
        for key, value in a.state_dict().items()
        if value.is_floating_point()
    )
    x = torch.rand(2, 2, 205, 6, 6, generator=torch.Generator().manual_seed(0))
    a.eval(), b.eval(), c.eval()
    with torch.no_grad():
        assert torch.equal(a(x), b(x)) and not torch.equal(a(x), c(x))
    # seed=None uses torch's default generator: two models differ
    d, e = cls(**config), cls(**config)
    weight = "final_layer.W" if cls is CapsNet3D else "final_layer.weight"
    assert not torch.equal(d.state_dict()[weight], e.state_dict()[weight])


def test_default_init_matches_torch_scale():
    """Seeded init is torch's default Conv/Linear init: bias within +-1/sqrt(fan_in)."""
    cnn = CNN3D(**CNN_SMALL, seed=0)
    conv = cnn.features.block2[0]
    fan_in = conv.weight[0].numel()
    assert conv.bias.abs().max() <= 1 / math.sqrt(fan_in)
    # kaiming_uniform(a=sqrt(5)) is uniform in +-1/sqrt(fan_in) as well
    assert conv.weight.abs().max() <= 1 / math.sqrt(fan_in)
    assert conv.weight.abs().max() > 0.8 / math.sqrt(fan_in)


def test_dropout_semantics_and_generator():
    drop = Dropout(0.25, generator=torch.Generator().manual_seed(0)).train()
    x = torch.ones(200_000)
    y = drop(x)
    kept = y != 0
    assert abs(kept.float().mean().item() - 0.75) < 0.01
    torch.testing.assert_close(y[kept], torch.full_like(y[kept], 1 / 0.75))
    drop.generator = torch.Generator().manual_seed(0)
    assert torch.equal(drop(x), y)
    assert drop(x.double()).dtype == torch.float64  # the mask does not promote the dtype
    assert torch.equal(drop.eval()(x), x)
    model = CapsNet3D(**CAPS_SMALL, seed=0)
    gen = torch.Generator()
    model.set_dropout_generator(gen)
    assert all(m.generator is gen for m in model.modules() if isinstance(m, Dropout))


@pytest.mark.parametrize(
    "make",
    [
        lambda: CNN3D(n_times=40, n_outputs=4, width=0.5, time_scale=0.1, seed=0),
        lambda: CapsNet3D(n_times=32, n_outputs=4, width=0.125, time_scale=0.1, seed=0),
    ],
    ids=["cnn3d", "capsnet3d"],
)
def test_fits_eight_samples(make):
    model = make()
    model.set_dropout_generator(torch.Generator().manual_seed(1))
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(8, 2, model.n_times, 6, 6, generator=gen)
    y = torch.arange(8) % 4
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    accuracy = 0.0
    for step in range(300):
        model.train()
        optimizer.zero_grad()
        model.loss(model(x), y).backward()
        optimizer.step()
        if step % 10 == 9:
            model.eval()
            with torch.no_grad():
                accuracy = (model.predict(model(x)) == y).float().mean().item()
            if accuracy == 1.0:
                break
    assert accuracy == 1.0, f"training accuracy {accuracy} after {step + 1} steps"


def test_cnn3d_batch_norm_option_keeps_forward_windows_exact():
    gen = torch.Generator().manual_seed(0)
    model = CNN3D(n_grids=2, n_times=24, n_outputs=3, width=0.25, time_scale=0.06,
                  batch_norm=True, seed=0)
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm3d)]
    assert len(bns) == 5
    with torch.no_grad():  # non-trivial running statistics
        for bn in bns:
            bn.running_mean.uniform_(-1, 1, generator=gen)
            bn.running_var.uniform_(0.5, 2, generator=gen)
    model.eval()
    x = torch.randn(2, 2, 40, 6, 6, generator=gen)
    seq = model.forward_windows(x, 24, 4)
    ref = torch.stack([model(x[:, :, s:s + 24]) for s in range(0, 40 - 24 + 1, 4)], dim=1)
    torch.testing.assert_close(seq, ref, rtol=1e-5, atol=1e-5)
    plain = CNN3D(n_grids=2, n_times=24, n_outputs=3, width=0.25, time_scale=0.06, seed=0)
    assert model.n_parameters == plain.n_parameters + sum(2 * m.num_features for m in bns)
    with pytest.raises(ValueError, match="batch_norm"):
        CNN3D(n_grids=2, n_times=24, n_outputs=3, batch_norm="yes")
