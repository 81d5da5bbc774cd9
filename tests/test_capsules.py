"""Capsule operations against slow, einsum-free reference loops written here."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robustemg.models.capsules import (
    FCCaps,
    _weighted_sum,
    capsule_lengths,
    he_normal_,
    margin_loss,
    squash,
)


def squash_loop(s: np.ndarray, eps: float) -> np.ndarray:
    """Reference squash, one capsule at a time."""
    out = np.zeros_like(s)
    for index in np.ndindex(s.shape[:-1]):
        vector = s[index]
        norm = math.sqrt(sum(float(x) ** 2 for x in vector))
        coef = 1.0 - 1.0 / (math.exp(norm) + eps)
        out[index] = [coef * float(x) / (norm + eps) for x in vector]
    return out


def fccaps_loop(u: np.ndarray, W: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    """Reference FCCaps forward with explicit loops over batch, k, i, d, z."""
    batch, n_in, d_in = u.shape
    n_out, _, _, d_out = W.shape
    out = np.zeros((batch, n_out, d_out))
    for n in range(batch):
        u_hat = np.zeros((n_out, n_in, d_out))
        for k in range(n_out):
            for i in range(n_in):
                for z in range(d_out):
                    u_hat[k, i, z] = sum(u[n, i, d] * W[k, i, d, z] for d in range(d_in))
        logits = np.zeros((n_out, n_in))
        for k in range(n_out):
            total = [sum(u_hat[k, j, z] for j in range(n_in)) for z in range(d_out)]
            for i in range(n_in):
                dot = sum(u_hat[k, i, z] * total[z] for z in range(d_out))
                logits[k, i] = dot / math.sqrt(d_out)
        c = np.zeros((n_out, n_in))
        for i in range(n_in):
            denominator = sum(math.exp(logits[k, i]) for k in range(n_out))
            for k in range(n_out):
                c[k, i] = math.exp(logits[k, i]) / denominator + b[k, i, 0]
        s = np.zeros((n_out, d_out))
        for k in range(n_out):
            for z in range(d_out):
                s[k, z] = sum(c[k, i] * u_hat[k, i, z] for i in range(n_in))
        out[n] = squash_loop(s, eps)
    return out


def margin_loop(lengths: np.ndarray, target: np.ndarray, m_plus, m_minus, lam) -> float:
    flat_lengths = lengths.reshape(-1, lengths.shape[-1])
    flat_target = target.reshape(-1)
    per_sample = []
    for row, label in zip(flat_lengths, flat_target, strict=True):
        total = 0.0
        for k, length in enumerate(row):
            if k == label:
                total += max(0.0, m_plus - length) ** 2
            else:
                total += lam * max(0.0, length - m_minus) ** 2
        per_sample.append(total)
    return sum(per_sample) / len(per_sample)


def test_squash_matches_loop_and_keeps_zero_vector():
    rng = np.random.default_rng(0)
    s = rng.normal(scale=2.0, size=(3, 4, 5))
    s[1, 2] = 0.0  # a dropped-out capsule
    got = squash(torch.from_numpy(s), eps=1e-20).numpy()
    np.testing.assert_allclose(got, squash_loop(s, 1e-20), rtol=1e-12, atol=1e-14)
    assert np.all(got[1, 2] == 0.0)
    # length 1 - exp(-|s|): the probability reading of a capsule
    lengths = np.linalg.norm(got, axis=-1)
    np.testing.assert_allclose(lengths, 1 - np.exp(-np.linalg.norm(s, axis=-1)), atol=1e-12)


def test_squash_gradient_finite_at_zero():
    s = torch.zeros(2, 8, requires_grad=True)
    squash(s).sum().backward()
    assert torch.isfinite(s.grad).all()


@pytest.mark.parametrize("grad", [True, False], ids=["autograd", "no-grad"])
def test_fccaps_matches_loop(grad):
    # No grad: the chunked inference path (5 samples: chunks of 2, 2, 1), with weights
    # large enough that the routing logits reach tens (the softmax must subtract the max).
    rng = np.random.default_rng(1)
    batch, n_in, d_in, n_out, d_out = 5, 5, 3, 4, 2
    layer = FCCaps(n_in, d_in, n_out, d_out).double()
    W = rng.normal(size=(n_out, n_in, d_in, d_out)) * (1.0 if grad else 3.0)
    b = rng.normal(scale=0.1, size=(n_out, n_in, 1))  # non-zero so that "+ b" is checked
    with torch.no_grad():
        layer.W.copy_(torch.from_numpy(W))
        layer.b.copy_(torch.from_numpy(b))
    u = rng.normal(size=(batch, n_in, d_in))
    with torch.set_grad_enabled(grad):
        got = layer(torch.from_numpy(u)).detach().numpy()
    assert got.shape == (batch, n_out, d_out)
    np.testing.assert_allclose(got, fccaps_loop(u, W, b, layer.eps), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("loop", [True, False])
def test_weighted_sum_paths_match_loop(loop):
    """The CPU accumulation loop and the accelerator bmm both give sum_i w[m, i] u[i, m]."""
    rng = np.random.default_rng(4)
    weights, u_hat = rng.normal(size=(5, 7)), rng.normal(size=(7, 5, 3))
    expected = np.zeros((5, 3))
    for m in range(5):
        for z in range(3):
            expected[m, z] = sum(weights[m, i] * u_hat[i, m, z] for i in range(7))
    got = _weighted_sum(torch.from_numpy(weights), torch.from_numpy(u_hat), loop=loop)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-12)


def test_fccaps_gradients_match_finite_differences():
    gen = torch.Generator().manual_seed(2)
    layer = FCCaps(4, 3, 3, 2).double()
    with torch.no_grad():
        layer.W.copy_(torch.randn(layer.W.shape, generator=gen, dtype=torch.float64))
        layer.b.copy_(0.1 * torch.randn(layer.b.shape, generator=gen, dtype=torch.float64))
    u = torch.randn(2, 4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda u, W, b: torch.func.functional_call(layer, {"W": W, "b": b}, (u,)),
        (u, layer.W, layer.b),
    )


def test_fccaps_init_is_keras_he_normal():
    n_out, n_in, d_in, d_out = 10, 300, 8, 8
    layer = FCCaps(n_in, d_in, n_out, d_out)
    std = math.sqrt(2.0 / (d_in * n_out * n_in))  # Keras fan-in of a 4-d kernel
    W = layer.W.detach()
    assert abs(W.std().item() / std - 1.0) < 0.02
    assert W.abs().max().item() <= 2.0 * std / 0.87962566103423978 + 1e-9  # truncated at 2 sigma
    assert torch.count_nonzero(layer.b) == 0
    assert layer.W.shape == (n_out, n_in, d_in, d_out) and layer.b.shape == (n_out, n_in, 1)


def test_fccaps_generator_reproducible():
    a, b = FCCaps(6, 8, 3, 8), FCCaps(6, 8, 3, 8)
    a.reset_parameters(torch.Generator().manual_seed(5))
    b.reset_parameters(torch.Generator().manual_seed(5))
    assert torch.equal(a.W, b.W)
    b.reset_parameters(torch.Generator().manual_seed(6))
    assert not torch.equal(a.W, b.W)


def test_he_normal_refuses_vectors():
    with pytest.raises(ValueError, match="shape"):
        he_normal_(torch.empty(5))


def test_fccaps_rejects_bad_shapes_and_sizes():
    layer = FCCaps(5, 3, 4, 2)
    with pytest.raises(ValueError, match=r"\(2, 5, 4\).*n_in=5.*d_in=3"):
        layer(torch.zeros(2, 5, 4))
    with pytest.raises(ValueError, match="n_out"):
        FCCaps(5, 3, 0, 2)


@pytest.mark.parametrize("shape", [(6, 5), (3, 4, 5)])
def test_margin_loss_matches_loop(shape):
    rng = np.random.default_rng(3)
    lengths = rng.uniform(0, 1, size=shape)
    target = rng.integers(0, shape[-1], size=shape[:-1])
    got = margin_loss(torch.from_numpy(lengths), torch.from_numpy(target), 0.8, 0.2, 0.3)
    assert got.shape == ()
    assert got.item() == pytest.approx(margin_loop(lengths, target, 0.8, 0.2, 0.3), rel=1e-12)


def test_margin_loss_hand_values():
    lengths = torch.tensor([[0.95, 0.05], [0.5, 0.5]])
    target = torch.tensor([0, 0])
    # sample 1: both margins met -> 0; sample 2: 0.4**2 + 0.5 * 0.4**2 = 0.24
    assert margin_loss(lengths, target).item() == pytest.approx(0.12, abs=1e-7)


def test_margin_loss_rejects_bad_targets():
    lengths = torch.rand(4, 3)
    with pytest.raises(ValueError, match=r"\(4, 3\).*\(3,\)"):
        margin_loss(lengths, torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="integer"):
        margin_loss(lengths, torch.zeros(4))
    with pytest.raises(ValueError, match=r"0\.\.2"):
        margin_loss(lengths, torch.tensor([0, 1, 2, 3]))


def test_capsule_lengths():
    v = torch.tensor([[[3.0, 4.0], [0.0, 0.0]]])
    assert torch.equal(capsule_lengths(v), torch.tensor([[5.0, 0.0]]))
