"""Capsule operations of Efficient-CapsNet: squash, the fully connected capsule layer, margin loss.

Efficient-CapsNet replaces Sabour et al.'s iterative routing-by-agreement with one
non-iterative self-attention step: each input capsule's prediction for an output
capsule is weighted by how much it agrees with the sum of all predictions for that
capsule. These are the pieces the 3D Dilated Efficient CapsNet's capsule block uses.

References
----------
.. [1] V. Mazzia, F. Salvetti, M. Chiaberge, "Efficient-CapsNet: capsule network with
   self-attention routing", Scientific Reports 11, 14634 (2021).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .switches import fast_paths_enabled

__all__ = ["squash", "capsule_lengths", "FCCaps", "margin_loss", "he_normal_"]

#: Efficient-CapsNet's squash epsilon (written ``10e-21`` in its code).
SQUASH_EPS = 1e-20

# Keras' he_normal draws from a normal truncated at two standard deviations and
# rescales the standard deviation so that the *truncated* distribution has the
# requested variance; this is the std of a unit normal truncated to [-2, 2].
_TRUNCATED_NORMAL_STD = 0.87962566103423978


def squash(s: torch.Tensor, eps: float = SQUASH_EPS) -> torch.Tensor:
    """Efficient-CapsNet's squash over the last axis.

    ``v = (1 - 1 / (exp(|s|) + eps)) * s / (|s| + eps)``: keeps the direction of ``s``
    and maps its length to ``1 - exp(-|s|)`` in [0, 1), so a capsule length reads as
    a probability.

    Parameters
    ----------
    s : torch.Tensor, shape (..., d)
        Capsule vectors.
    eps : float
        Keeps the zero vector at zero instead of 0/0.

    Returns
    -------
    torch.Tensor, shape (..., d)
    """
    # vector_norm's backward is 0 (not NaN) at the zero vector, so dropped-out
    # (all-zero) capsules do not poison the gradients.
    norm = torch.linalg.vector_norm(s, dim=-1, keepdim=True)  # (..., 1)
    return (1.0 - 1.0 / (torch.exp(norm) + eps)) * (s / (norm + eps))


def capsule_lengths(v: torch.Tensor) -> torch.Tensor:
    """Euclidean length of each capsule: ``(..., d) -> (...)``; the class scores of a CapsNet."""
    return torch.linalg.vector_norm(v, dim=-1)


def he_normal_(tensor: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Keras ``he_normal`` in place: truncated normal with std ``sqrt(2 / fan_in)``.

    Keras computes the fan-in of an n-d kernel as ``shape[-2] * prod(shape[:-2])``,
    which for ``W`` of shape ``(n_out, n_in, d_in, d_out)`` is ``d_in * n_out * n_in``.
    Efficient-CapsNet initialises its capsule weights this way; we keep its scale.

    Parameters
    ----------
    tensor : torch.Tensor, at least 2-d
    generator : torch.Generator, optional
        Source of randomness; None uses torch's default generator.
    """
    if tensor.ndim < 2:
        raise ValueError(f"he_normal_ needs a tensor of >= 2 dims, got shape {tuple(tensor.shape)}")
    fan_in = tensor.shape[-2] * math.prod(tensor.shape[:-2])
    std = math.sqrt(2.0 / fan_in) / _TRUNCATED_NORMAL_STD
    with torch.no_grad():
        return nn.init.trunc_normal_(
            tensor, mean=0.0, std=std, a=-2.0 * std, b=2.0 * std, generator=generator
        )


def _weighted_sum(
    weights: torch.Tensor, u_hat: torch.Tensor, loop: bool | None = None
) -> torch.Tensor:
    """``sum_i weights[m, i] * u_hat[i, m, :]``: (m, i) and (i, m, z) -> (m, z).

    On CPU (``loop`` None or True) one input capsule is accumulated at a time: that
    reads ``u_hat`` once, in memory order, with the (m, z) accumulator in cache, about
    twice as fast as the broadcast product or ``bmm`` over m (which strides across
    ``u_hat``). On accelerators, where a kernel launch per capsule would dominate, it
    is one ``bmm``.
    """
    if loop is None:
        loop = u_hat.device.type == "cpu"
    if not loop:
        return torch.bmm(weights.unsqueeze(1), u_hat.transpose(0, 1)).squeeze(1)  # (m, z)
    weights_t = weights.t().contiguous()  # (i, m)
    out = torch.zeros(u_hat.shape[1:], dtype=u_hat.dtype, device=u_hat.device)  # (m, z)
    for i in range(u_hat.shape[0]):
        out.addcmul_(weights_t[i].unsqueeze(-1), u_hat[i])
    return out


def _dot_each(u_hat: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """``u_hat[i, m, :] . vectors[m, :]``: (i, m, z) and (m, z) -> (m, i), one read of ``u_hat``."""
    m, z = vectors.shape
    return torch.bmm(u_hat.transpose(0, 1), vectors.view(m, z, 1)).view(m, -1)  # (m, i)


def _softmax_over_outputs(logits: torch.Tensor) -> torch.Tensor:
    """``torch.softmax(logits, dim=1)`` for (n, k, i) logits, in place, without autograd.

    torch's softmax over a middle axis takes a slow path on CPU once n > 1; max, exp
    and sum over the axis are each vectorised along the contiguous i.
    """
    logits.sub_(logits.amax(dim=1, keepdim=True)).exp_()
    return logits.div_(logits.sum(dim=1, keepdim=True))


class _SelfAttentionRouting(torch.autograd.Function):
    """Efficient-CapsNet routing from predictions ``u_hat`` to output capsules ``s``.

    Forward, with m = (batch, k) flattened::

        total[m] = sum_i u_hat[i, m]
        c0[m, i] = softmax over k of (u_hat[i, m] . total[m]) / sqrt(z)
        s[m]     = sum_i (c0[m, i] + prior[k, i]) u_hat[i, m]

    A hand-written backward touches the large ``u_hat``-sized tensors about half as
    often as autograd through the broadcast expressions; the routing dominates the
    CapsNet's head. Tests compare it with finite differences and a loop reference.
    """

    @staticmethod
    def forward(ctx, u_hat: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        # u_hat (i, batch, k, z); prior (k, i)
        n_in, batch, n_out, d_out = u_hat.shape
        scale = 1.0 / math.sqrt(d_out)
        flat = u_hat.reshape(n_in, batch * n_out, d_out)  # (i, m, z), a view
        total = flat.sum(dim=0)  # (m, z)
        logits = _dot_each(flat, total).view(batch, n_out, n_in) * scale  # (batch, k, i)
        c0 = torch.softmax(logits, dim=1)  # over the output capsules k
        c = c0 + prior  # (batch, k, i)
        s = _weighted_sum(c.view(batch * n_out, n_in), flat)  # (m, z)
        ctx.save_for_backward(u_hat, prior, total, c0)
        return s.view(batch, n_out, d_out)  # (batch, k, z)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u_hat, prior, total, c0 = ctx.saved_tensors
        n_in, batch, n_out, d_out = u_hat.shape
        scale = 1.0 / math.sqrt(d_out)
        flat = u_hat.reshape(n_in, batch * n_out, d_out)  # (i, m, z)
        grad_s = grad_s.reshape(batch * n_out, d_out)  # (m, z)
        grad_c = _dot_each(flat, grad_s).view(batch, n_out, n_in)  # (batch, k, i)
        grad_prior = grad_c.sum(dim=0)  # (k, i)
        # softmax backward over k, then the 1/sqrt(z) of the logits
        grad_logits = c0 * (grad_c - (c0 * grad_c).sum(dim=1, keepdim=True)) * scale
        grad_logits = grad_logits.view(batch * n_out, n_in)  # (m, i)
        grad_total = _weighted_sum(grad_logits, flat)  # (m, z)
        # (i, m) copies made contiguous so that grad_u_hat comes out contiguous (i, m, z)
        c_t = (c0 + prior).view(batch * n_out, n_in).t().contiguous()  # (i, m)
        grad_logits_t = grad_logits.t().contiguous()  # (i, m)
        # d s / d u_hat, d logits / d u_hat (through the dot), d total / d u_hat
        grad_u_hat = c_t.unsqueeze(-1) * grad_s  # (i, m, z)
        grad_u_hat.addcmul_(grad_logits_t.unsqueeze(-1), total)
        grad_u_hat.add_(grad_total)
        return grad_u_hat.view(n_in, batch, n_out, d_out), grad_prior


class FCCaps(nn.Module):
    """Fully connected capsule layer with Efficient-CapsNet's self-attention routing.

    For input capsules ``u`` (batch, n_in, d_in)::

        u_hat[k, i] = u[i] @ W[k, i]                                  # (d_out,)
        c[k, i]     = (u_hat[k, i] . sum_j u_hat[k, j]) / sqrt(d_out)
        c           = softmax over k (the output capsules) of c, then c + b
        s[k]        = sum_i c[k, i] u_hat[k, i]
        v           = squash(s)

    Parameters
    ----------
    n_in, d_in : int
        Number and dimension of the input capsules.
    n_out, d_out : int
        Number and dimension of the output capsules.
    eps : float
        Epsilon of the output squash.

    Attributes
    ----------
    W : nn.Parameter, shape (n_out, n_in, d_in, d_out)
        Prediction matrices, Keras he-normal initialised.
    b : nn.Parameter, shape (n_out, n_in, 1)
        Log-prior added to the routing coefficients after the softmax, zeros.

    Notes
    -----
    ``n_out * n_in * (d_in * d_out + 1)`` parameters.

    References
    ----------
    .. [1] V. Mazzia, F. Salvetti, M. Chiaberge, "Efficient-CapsNet: capsule network
       with self-attention routing", Scientific Reports 11, 14634 (2021).
    """

    def __init__(self, n_in: int, d_in: int, n_out: int, d_out: int, *, eps: float = SQUASH_EPS):
        super().__init__()
        for name, value in (("n_in", n_in), ("d_in", d_in), ("n_out", n_out), ("d_out", d_out)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"FCCaps: {name} must be an int >= 1, got {value!r}")
        self.n_in, self.d_in, self.n_out, self.d_out = n_in, d_in, n_out, d_out
        self.eps = float(eps)
        self.W = nn.Parameter(torch.empty(n_out, n_in, d_in, d_out))
        self.b = nn.Parameter(torch.empty(n_out, n_in, 1))
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """He-normal ``W`` (from ``generator``; None = torch's default) and zero ``b``."""
        he_normal_(self.W, generator=generator)
        with torch.no_grad():
            self.b.zero_()

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """Route input capsules to output capsules.

        Parameters
        ----------
        u : torch.Tensor, shape (batch, n_in, d_in)

        Returns
        -------
        torch.Tensor, shape (batch, n_out, d_out)
        """
        if u.ndim != 3 or u.shape[1:] != (self.n_in, self.d_in):
            raise ValueError(
                f"FCCaps: u has shape {tuple(u.shape)}; expected (batch, n_in={self.n_in}, "
                f"d_in={self.d_in})"
            )
        batch = u.shape[0]
        if (
            fast_paths_enabled()
            and u.device.type == "cpu"
            and not (torch.is_grad_enabled() and (u.requires_grad or self.W.requires_grad))
        ):
            return self._route_without_grad(u, self._inference_weight())
        # Batched over input capsules i: (i, batch, d_in) @ (i, d_in, n_out * d_out). This
        # layout makes every reduction over i a reduction over the leading axis.
        weight = self.W.permute(1, 2, 0, 3).reshape(self.n_in, self.d_in, -1)  # (i, d_in, k * z)
        # The primary capsules arrive as a permuted view (capsule dimension strided by n_in);
        # bmm reads a contiguous copy faster, with the same bits.
        u_hat = torch.bmm(u.contiguous().transpose(0, 1), weight)  # (i, batch, k * z)
        u_hat = u_hat.view(self.n_in, batch, self.n_out, self.d_out)  # (i, batch, k, z)
        s = _SelfAttentionRouting.apply(u_hat, self.b[:, :, 0])  # (batch, k, z)
        return squash(s, self.eps)

    #: Samples per chunk of :meth:`_route_without_grad`: small enough that a chunk's
    #: ``u_hat`` (chunk x 1904 x 65 x 8 floats at paper size) stays in cache, large
    #: enough to amortise the per-chunk calls.
    INFERENCE_CHUNK = 2

    def _inference_weight(self) -> torch.Tensor:
        """``W`` as (n_in, d_in, n_out * d_out), cached while ``W`` is unchanged (no grad).

        The permuted copy is as large as ``W`` (tens of MB at paper size): rebuilding it
        for every window of a window-by-window evaluation would cost more than the
        routing itself.
        """
        stamp = (self.W._version, self.W.data_ptr(), self.W.device, self.W.dtype)
        cached = getattr(self, "_weight_cache", None)
        if cached is None or cached[0] != stamp:
            weight = self.W.detach().permute(1, 2, 0, 3).reshape(self.n_in, self.d_in, -1)
            cached = (stamp, weight.contiguous())  # (i, d_in, k * z)
            self._weight_cache = cached  # a plain attribute: not in the state_dict
        return cached[1]

    def _route_without_grad(self, u: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """The forward on CPU without autograd: the same routing, a few samples at a time.

        Evaluation scores thousands of windows per call; in chunks of
        :attr:`INFERENCE_CHUNK` samples each pass over ``u_hat`` runs in cache instead
        of memory, and the per-capsule loop of the autograd path (a fixed cost per
        call) is replaced by ``bmm``.

        Parameters
        ----------
        u : torch.Tensor, shape (batch, n_in, d_in)
        weight : torch.Tensor, shape (n_in, d_in, n_out * d_out)

        Returns
        -------
        torch.Tensor, shape (batch, n_out, d_out)
        """
        out = u.new_empty(u.shape[0], self.n_out, self.d_out)
        # One contiguous (i, batch, d_in) copy: the primary capsules arrive with the capsule
        # dimension strided by n_in (a permuted trunk output), and bmm over such a view
        # was 8x slower at the demo's size than over the copy (same bits).
        u_t = u.transpose(0, 1).contiguous()  # (i, batch, d_in)
        for b0 in range(0, u.shape[0], self.INFERENCE_CHUNK):
            u_hat = torch.bmm(u_t[:, b0 : b0 + self.INFERENCE_CHUNK], weight)  # (i, n, k * z)
            out[b0 : b0 + u_hat.shape[1]] = self._route_predictions(u_hat)
        return out

    def _route_predictions(self, u_hat: torch.Tensor) -> torch.Tensor:
        """Self-attention routing of one chunk's predictions to squashed output capsules (no grad).

        Parameters
        ----------
        u_hat : torch.Tensor, shape (n_in, n, n_out * d_out)
            ``u_hat[i, b] = u[b, i] @ W[:, i]`` for ``n`` samples.

        Returns
        -------
        torch.Tensor, shape (n, n_out, d_out)
        """
        n_in, n_out, d_out = self.n_in, self.n_out, self.d_out
        n = u_hat.shape[1]
        u_hat = u_hat.reshape(n_in, n * n_out, d_out)  # (i, m, z) with m = (n, k)
        total = u_hat.sum(dim=0)  # (m, z)
        logits = _dot_each(u_hat, total).view(n, n_out, n_in)  # (n, k, i)
        c = _softmax_over_outputs(logits.mul_(1.0 / math.sqrt(d_out))).add_(self.b[:, :, 0])
        # sum_i c[m, i] u_hat[i, m]: bmm over m on a transposed view of u_hat
        s = torch.bmm(c.view(n * n_out, 1, n_in), u_hat.transpose(0, 1))  # (m, 1, z)
        return squash(s.view(n, n_out, d_out), self.eps)

    def extra_repr(self) -> str:
        return f"n_in={self.n_in}, d_in={self.d_in}, n_out={self.n_out}, d_out={self.d_out}"


def margin_loss(
    lengths: torch.Tensor,
    target: torch.Tensor,
    m_plus: float = 0.9,
    m_minus: float = 0.1,
    lam: float = 0.5,
) -> torch.Tensor:
    """Capsule margin loss, summed over classes and averaged over samples.

    ``L = sum_k T_k max(0, m_plus - |v_k|)^2 + lam (1 - T_k) max(0, |v_k| - m_minus)^2``
    with ``T`` the one-hot target.

    Parameters
    ----------
    lengths : torch.Tensor, shape (..., n_classes)
        Output capsule lengths. Any leading shape (batch, or batch x windows).
    target : torch.Tensor of int, shape (...)
        Class indices in ``[0, n_classes)``, the leading shape of ``lengths``.
    m_plus, m_minus : float
        Margins a present class must exceed and an absent class must stay under.
    lam : float
        Down-weighting of the absent classes.

    Returns
    -------
    torch.Tensor, scalar
    """
    if lengths.ndim < 1 or target.shape != lengths.shape[:-1]:
        raise ValueError(
            f"margin_loss: lengths has shape {tuple(lengths.shape)} and target "
            f"{tuple(target.shape)}; expected (..., n_classes) and (...)"
        )
    if target.dtype.is_floating_point or target.dtype == torch.bool:
        raise ValueError(f"margin_loss: target must hold integer class indices, got {target.dtype}")
    n_classes = lengths.shape[-1]
    if target.numel() and (int(target.min()) < 0 or int(target.max()) >= n_classes):
        raise ValueError(
            f"margin_loss: target holds classes {int(target.min())}..{int(target.max())}; "
            f"expected 0..{n_classes - 1}"
        )
    present = F.one_hot(target, num_classes=n_classes).to(lengths.dtype)  # (..., n_classes)
    loss = present * torch.clamp(m_plus - lengths, min=0.0) ** 2 + lam * (1.0 - present) * (
        torch.clamp(lengths - m_minus, min=0.0) ** 2
    )
    return loss.sum(dim=-1).mean()
