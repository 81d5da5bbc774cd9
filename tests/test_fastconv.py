"""Fast Conv3d formulations against F.conv3d: FFT overlap-save, im2col, dispatch, cache."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from reference import conv3d_folded
from robustemg.models import CNN3D, CapsNet3D, fastconv
from robustemg.models.base import run_sequential


def rand(*shape, seed=0, dtype=torch.float64):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


@pytest.mark.parametrize(
    "x_shape, w_shape, n_fft",
    [
        ((2, 3, 60, 6, 6), (4, 3, 20, 2, 2), None),  # one block
        ((1, 2, 130, 5, 4), (3, 2, 17, 2, 1), 32),  # 8 blocks, last one padded
        ((2, 1, 40, 3, 3), (2, 1, 40, 3, 3), None),  # kernel as long as the input
        ((1, 2, 90, 2, 2), (5, 2, 16, 1, 1), 31),  # odd n_fft, 1x1 spatial kernel
    ],
)
def test_fft_equals_direct_conv(x_shape, w_shape, n_fft):
    x, w, b = rand(*x_shape, seed=1), rand(*w_shape, seed=2), rand(w_shape[0], seed=3)
    expected = F.conv3d(x, w, b)
    got = fastconv.conv3d_fft(x, w, b, n_fft=n_fft)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-10)
    # the same with a precomputed spectrum
    n = n_fft or fastconv.fft_block_samples(x_shape[2], w_shape[2])
    spectrum = fastconv.kernel_spectrum(w, n)
    torch.testing.assert_close(
        fastconv.conv3d_fft(x, w, None, n_fft=n, spectrum=spectrum),
        F.conv3d(x, w),
        rtol=0,
        atol=1e-10,
    )


def test_fft_float32_is_as_accurate_as_direct():
    """At CNN3D's paper size the float32 FFT is no further from float64 than F.conv3d."""
    x = rand(1, 16, 700, 4, 4, seed=4, dtype=torch.float32).abs()
    w = 0.02 * rand(32, 16, 100, 2, 2, seed=5, dtype=torch.float32)
    exact = F.conv3d(x.double(), w.double())
    fft_err = (fastconv.conv3d_fft(x, w).double() - exact).abs().max()
    direct_err = (F.conv3d(x, w).double() - exact).abs().max()
    assert fft_err <= max(direct_err, 1e-6 * exact.abs().max())


def test_fft_gradients_equal_direct():
    x = rand(2, 2, 50, 4, 4, seed=6).requires_grad_()
    w = rand(3, 2, 20, 2, 2, seed=7).requires_grad_()
    b = rand(3, seed=8).requires_grad_()
    upstream = rand(2, 3, 31, 3, 3, seed=9)
    grads_fft = torch.autograd.grad(
        (fastconv.conv3d_fft(x, w, b, n_fft=24) * upstream).sum(), (x, w, b)
    )
    grads_ref = torch.autograd.grad((F.conv3d(x, w, b) * upstream).sum(), (x, w, b))
    for got, expected in zip(grads_fft, grads_ref, strict=True):
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "x_shape, w_shape",
    [((2, 16, 30, 2, 2), (8, 16, 4, 2, 2)), ((1, 20, 9, 3, 4), (5, 20, 3, 2, 3))],
)
def test_im2col_equals_direct_conv(x_shape, w_shape, monkeypatch):
    x, w, b = rand(*x_shape, seed=10), rand(*w_shape, seed=11), rand(w_shape[0], seed=12)
    expected = F.conv3d(x, w, b)
    torch.testing.assert_close(fastconv.conv3d_im2col(x, w, b), expected, rtol=0, atol=1e-10)
    monkeypatch.setattr(fastconv, "IM2COL_CHUNK_ELEMENTS", 1)  # one time step per chunk
    torch.testing.assert_close(
        fastconv.conv3d_im2col(x, w, None), F.conv3d(x, w), rtol=0, atol=1e-10
    )


@pytest.mark.parametrize("dilation, kernel", [(1, (3, 2, 2)), (5, (3, 2, 2)), (2, (4, 2, 3))])
def test_folded_and_taps_equal_direct_conv(dilation, kernel):
    x = rand(2, 6, 40, 4, 5, seed=19)
    w, b = rand(7, 6, *kernel, seed=20), rand(7, seed=21)
    expected = F.conv3d(x, w, b, dilation=(dilation, 1, 1))
    for got in (
        conv3d_folded(x, w, b, dilation),
        fastconv.conv3d_taps(x, w, b, dilation),
    ):
        assert got.shape == expected.shape
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-10)
    torch.testing.assert_close(
        fastconv.conv3d_taps(x, w, None, dilation),
        F.conv3d(x, w, dilation=(dilation, 1, 1)),
        rtol=0,
        atol=1e-10,
    )


def test_dispatch_rules():
    assert fastconv.uses_fft(nn.Conv3d(2, 8, (100, 2, 2)))
    assert not fastconv.uses_fft(nn.Conv3d(2, 8, (100, 2, 2), dilation=(2, 1, 1)))
    assert not fastconv.uses_fft(nn.Conv3d(2, 8, (3, 2, 2)))
    assert fastconv.uses_im2col(nn.Conv3d(64, 128, (4, 2, 2)))
    assert not fastconv.uses_im2col(nn.Conv3d(128, 128, (3, 2, 2), dilation=(4, 1, 1)))
    assert not fastconv.uses_im2col(nn.Conv3d(2, 128, (3, 2, 2)))
    assert fastconv.uses_channels_last(nn.Conv3d(128, 256, (3, 2, 2), dilation=(16, 1, 1)))
    assert not fastconv.uses_channels_last(nn.Conv3d(256, 256, (3, 2, 2), dilation=(64, 1, 1)))
    assert not fastconv.uses_channels_last(nn.Conv3d(2, 128, (3, 2, 2), dilation=(4, 1, 1)))
    assert fastconv.uses_taps(nn.Conv3d(256, 256, (3, 2, 2), dilation=(64, 1, 1)))
    assert not fastconv.uses_taps(nn.Conv3d(128, 256, (3, 2, 2), dilation=(16, 1, 1)))
    assert fastconv.fft_block_samples(410, 100) == 432  # one block of a fast size
    assert fastconv.fft_block_samples(2458, 100) == 512  # blocks of FFT_MAX_BLOCK
    with pytest.raises(ValueError, match="n_samples=5 is shorter than the kernel"):
        fastconv.fft_block_samples(5, 10)


def test_spectrum_cache_follows_weight_updates():
    conv = nn.Conv3d(2, 3, (20, 2, 2))
    x = rand(1, 2, 40, 3, 3, seed=13, dtype=torch.float32)
    with torch.no_grad():
        before = fastconv.conv3d(conv, x)
        torch.testing.assert_close(before, conv(x), rtol=0, atol=1e-5)
        conv.weight.mul_(-2.0)  # in place, like an optimizer step: bumps weight._version
        after = fastconv.conv3d(conv, x)
    torch.testing.assert_close(after, conv(x), rtol=0, atol=1e-5)
    assert not torch.allclose(before, after)


@pytest.mark.parametrize(
    "model",
    [
        CNN3D(n_times=205, n_outputs=5, width=0.25, time_scale=0.5, seed=0),
        CapsNet3D(n_times=205, n_outputs=5, width=0.25, time_scale=0.5, seed=0),
    ],
    ids=["cnn3d", "capsnet3d"],
)
def test_trunk_equals_module_forward(model):
    x = rand(2, 2, 240, 6, 6, seed=14, dtype=torch.float32).abs()
    model.eval()
    with torch.no_grad():
        expected = model.features(x)
        torch.testing.assert_close(model.trunk(x), expected, rtol=0, atol=1e-5)
        torch.testing.assert_close(run_sequential(model.features, x), expected, rtol=0, atol=1e-5)
    # training mode (autograd on): the differentiable FFT, gradients as the modules'
    model.train()
    model.set_dropout_generator(torch.Generator().manual_seed(0))
    fast = torch.autograd.grad(model.trunk(x).square().sum(), model.features[0][0].weight)[0]
    model.set_dropout_generator(torch.Generator().manual_seed(0))
    slow = torch.autograd.grad(model.features(x).square().sum(), model.features[0][0].weight)[0]
    torch.testing.assert_close(fast, slow, rtol=1e-4, atol=1e-6)


def test_forward_windows_head_chunks_equal_one_call(monkeypatch):
    """Without autograd the head runs in chunks of windows: same scores as one call."""
    from robustemg.models import base

    model = CapsNet3D(n_times=205, n_outputs=5, width=0.25, time_scale=0.5, seed=0).eval()
    x = rand(2, 2, 260, 6, 6, seed=15, dtype=torch.float32).abs()
    with torch.no_grad():
        whole = model.forward_windows(x, 205, 10)  # 12 windows: one head call
        monkeypatch.setattr(base, "HEAD_CHUNK_WINDOWS", 5)
        chunked = model.forward_windows(x, 205, 10)
    torch.testing.assert_close(chunked, whole, rtol=0, atol=1e-6)
    assert chunked.shape == (2, 6, 5)


@pytest.mark.parametrize("batch", [1, 3, 9])
def test_fccaps_without_grad_equals_the_autograd_path(batch):
    """FCCaps' chunked no-grad routing equals its differentiable path (and a plain loop)."""
    from robustemg.models import FCCaps

    layer = FCCaps(23, 8, 5, 8)
    with torch.no_grad():
        layer.W.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(16))
        layer.b.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(17))
    u = rand(batch, 23, 8, seed=18, dtype=torch.float32)
    with torch.no_grad():
        fast = layer(u)
    slow = layer(u.clone().requires_grad_())  # autograd path
    torch.testing.assert_close(fast, slow.detach(), rtol=0, atol=1e-6)
    # A loop over samples and output capsules, straight from the definition.
    W, b = layer.W.detach(), layer.b.detach()
    for n in range(batch):
        u_hat = torch.einsum("id,kidz->kiz", u[n], W)  # (k, i, z)
        agreement = (u_hat * u_hat.sum(1, keepdim=True)).sum(-1) / 8**0.5  # (k, i)
        c = torch.softmax(agreement, dim=0) + b[:, :, 0]
        s = (c[..., None] * u_hat).sum(1)  # (k, z)
        norm = s.norm(dim=-1, keepdim=True)
        expected = (1 - 1 / (torch.exp(norm) + 1e-20)) * s / (norm + 1e-20)
        torch.testing.assert_close(fast[n], expected, rtol=0, atol=1e-6)
    with torch.no_grad():
        layer.W.mul_(-0.5)  # in place, like an optimizer step: the cached layout is stale
        again = layer(u)
    torch.testing.assert_close(again, layer(u.clone().requires_grad_()).detach(), rtol=0, atol=1e-6)
    assert not torch.allclose(again, fast)


def test_fast_paths_off_runs_the_modules_and_restores_on_exit(monkeypatch):
    """Inside fast_paths(enabled=False) no fast formulation runs; the state comes back, also on error."""
    from robustemg.models import FCCaps, fast_paths, fast_paths_enabled

    def forbidden(*args, **kwargs):
        raise AssertionError("a fast path ran inside fast_paths(enabled=False)")

    model = CNN3D(n_times=205, n_outputs=5, width=0.25, time_scale=0.5, seed=0).eval()
    caps = FCCaps(6, 8, 3, 8)
    x = rand(1, 2, 205, 6, 6, seed=22, dtype=torch.float32).abs()
    u = rand(2, 6, 8, seed=23, dtype=torch.float32)
    with torch.no_grad():
        fast_scores, fast_caps = model(x), caps(u)
        for name in ("conv3d_fft", "conv3d_im2col", "conv3d_taps"):
            monkeypatch.setattr(fastconv, name, forbidden)
        monkeypatch.setattr(FCCaps, "_route_without_grad", forbidden)
        with fast_paths(enabled=False):
            assert not fast_paths_enabled()
            native_scores, native_caps = model(x), caps(u)
            with fast_paths(enabled=True):  # nested: restores the outer state
                assert fast_paths_enabled()
            assert not fast_paths_enabled()
    torch.testing.assert_close(native_scores, fast_scores, rtol=0, atol=1e-5)
    torch.testing.assert_close(native_caps, fast_caps, rtol=0, atol=1e-6)
    assert fast_paths_enabled()
    with pytest.raises(RuntimeError, match="inside"):
        with fast_paths(enabled=False):
            raise RuntimeError("inside")
    assert fast_paths_enabled()
    with pytest.raises(TypeError, match="expected True or False"):
        with fast_paths(enabled=0):
            pass
