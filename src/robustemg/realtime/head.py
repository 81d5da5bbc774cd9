"""Reduced-precision heads for the streaming decoder: weights at half the bytes or less, float32 arithmetic.

At paper size CapsNet3D's capsule head (:class:`~robustemg.models.capsules.FCCaps`)
reads its 32 MB of prediction matrices once per step: the step is bound by memory
bandwidth, not arithmetic. :func:`reduce_head` swaps a model's head layers (outside
the trunk ``features``) for copies that keep their weights in a narrower type:

- ``"bfloat16"`` / ``"float16"``: the weights (and biases, the routing prior) rounded
  to that type, half the bytes;
- ``"int8"``: symmetric 8-bit weights with float32 scales, one per output row of a
  ``Linear`` and, for an ``FCCaps``, one per input capsule ``i`` and input dimension
  ``d`` (the rows ``W[:, i, d, :]`` that ``u[i, d]`` multiplies, so the scale is
  applied to ``u`` instead of the weights); biases and the prior in float32: about
  a quarter of the bytes (0.26 times at paper size).

Every layer computes in float32: the weights are up-cast a block at a time into a
small buffer that stays in cache (for ``FCCaps`` a block of input capsules; a
``Linear`` at once, small as they are), and the capsule routing runs in float32 on
the float32 prediction vectors. Only the weights' rounding differs from the float32
head.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..core.validation import check_option
from ..models.capsules import FCCaps, squash

__all__ = [
    "HEAD_DTYPES",
    "ReducedFCCaps",
    "ReducedLinear",
    "check_head_dtype",
    "head_weight_bytes",
    "reduce_head",
]

#: The ``head_dtype`` settings of :class:`~robustemg.realtime.StreamingDecoder`;
#: ``"float32"`` (or None) is the model's own head, untouched.
HEAD_DTYPES = ("float32", "bfloat16", "float16", "int8")

_TORCH_DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16, "int8": torch.int8}


def check_head_dtype(value: object) -> str:
    """``value`` as one of :data:`HEAD_DTYPES` (None reads as ``"float32"``), else a ValueError naming ``head_dtype``."""
    if value is None:
        return "float32"
    if not isinstance(value, str):
        # check_option would compare torch.float16 == "float16" and fail with a
        # message that hides why; name the type instead.
        raise ValueError(
            f"'head_dtype' = {value!r}: expected one of {list(HEAD_DTYPES)} (a string) or None"
        )
    return check_option("head_dtype", value, HEAD_DTYPES)


def _quantize_int8(weight: torch.Tensor, dims: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric int8 of ``weight`` with one scale per slice over ``dims`` (kept as size 1).

    ``weight ~= q * scale`` with ``|q| <= 127``; an all-zero slice gets scale 1 (q = 0).
    """
    amax = weight.abs().amax(dim=dims, keepdim=True)
    scale = torch.where(amax > 0, amax / 127.0, torch.ones_like(amax))
    q = torch.round(weight / scale).clamp_(-127, 127).to(torch.int8)
    return q, scale.float()


def _narrow(tensor: torch.Tensor, dtype: str) -> torch.Tensor:
    """A bias or prior in the head's storage type: the float type itself, float32 for int8."""
    return tensor.detach().float().clone() if dtype == "int8" else tensor.detach().to(_TORCH_DTYPES[dtype])


class ReducedLinear(nn.Module):
    """An ``nn.Linear`` whose weight is stored in bfloat16, float16 or int8 and applied in float32.

    Parameters
    ----------
    linear : nn.Linear
        The layer to copy (its weights are read once).
    dtype : {"bfloat16", "float16", "int8"}
        Storage type; int8 has one float32 scale per output row.
    """

    weight: torch.Tensor  # (out, in), narrow
    scale: torch.Tensor | None  # (out,) for int8
    bias: torch.Tensor | None  # (out,)

    def __init__(self, linear: nn.Linear, dtype: str):
        super().__init__()
        self.dtype_name = dtype
        self.in_features, self.out_features = linear.in_features, linear.out_features
        weight = linear.weight.detach().float()  # (out, in)
        if dtype == "int8":
            q, scale = _quantize_int8(weight, (1,))
            self.register_buffer("weight", q)
            self.register_buffer("scale", scale[:, 0])  # (out,)
        else:
            self.register_buffer("weight", weight.to(_TORCH_DTYPES[dtype]))
            self.scale = None
        self.register_buffer("bias", None if linear.bias is None else _narrow(linear.bias, dtype))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x @ W.T + b`` in float32: (..., in_features) -> (..., out_features)."""
        # The head's Linears are small (CNN3D's largest is 0.7 MB in float32): one
        # up-cast of the whole weight per call costs microseconds.
        weight = self.weight.float()
        if self.scale is not None:
            y = F.linear(x, weight).mul_(self.scale)
            return y if self.bias is None else y.add_(self.bias)
        if self.bias is None:
            return F.linear(x, weight)
        return F.linear(x, weight, self.bias.float())  # one addmm, as nn.Linear

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, dtype={self.dtype_name}"


class ReducedFCCaps(nn.Module):
    """:class:`~robustemg.models.capsules.FCCaps` for inference with its weights in a narrower type.

    The prediction vectors ``u_hat[i] = u[i] @ W[:, i]`` are computed a block of
    :attr:`chunk` input capsules at a time: the block's weights are up-cast into a
    float32 buffer small enough for cache and multiplied there (int8: then scaled by
    each matrix's scale), and the block's share of ``sum_i u_hat[i]`` is added
    while it is still in cache. The self-attention routing then runs in float32 over
    the same blocks: for each input capsule the softmax over the output capsules of
    its agreement with the sum, plus the prior, weights its predictions in the
    output capsules' sums, which are squashed. This is FCCaps' routing (the same
    formula, float32 throughout) in another order of summation.

    Parameters
    ----------
    caps : FCCaps
        The layer to copy.
    dtype : {"bfloat16", "float16", "int8"}
        Storage type of ``W`` (and of the prior ``b``, float32 for int8).
    chunk : int
        Input capsules per block.
    """

    weight: torch.Tensor  # (n_in, d_in, n_out * d_out), narrow
    scale: torch.Tensor | None  # (n_in, d_in) for int8
    prior: torch.Tensor  # (n_in, n_out)

    def __init__(self, caps: FCCaps, dtype: str, *, chunk: int = 128):
        super().__init__()
        self.dtype_name = dtype
        self.n_in, self.d_in, self.n_out, self.d_out = caps.n_in, caps.d_in, caps.n_out, caps.d_out
        self.eps = caps.eps
        self.chunk = int(chunk)
        # (n_out, n_in, d_in, d_out) -> (n_in, d_in, n_out * d_out), FCCaps' inference layout
        weight = caps.W.detach().float().permute(1, 2, 0, 3).contiguous()
        weight = weight.view(self.n_in, self.d_in, self.n_out, self.d_out)
        if dtype == "int8":
            # One scale per row (i, d) of the (n_in, d_in, n_out * d_out) layout, i.e.
            # shared by the d-th rows of input capsule i's matrices: folded into u[i, d].
            q, scale = _quantize_int8(weight.view(self.n_in, self.d_in, -1), (2,))
            self.register_buffer("weight", q)
            self.register_buffer("scale", scale[:, :, 0])  # (i, d_in)
        else:
            self.register_buffer("weight", weight.view(self.n_in, self.d_in, -1).to(_TORCH_DTYPES[dtype]))
            self.scale = None
        # The prior b (n_out, n_in, 1) as (n_in, n_out): a block's rows are contiguous.
        self.register_buffer("prior", _narrow(caps.b[:, :, 0].t().contiguous(), dtype))
        # Working memory, reused by every call (not weights: plain attributes).
        self._u_hat = torch.empty(self.n_in, self.n_out, self.d_out)
        self._buffer = torch.empty(self.chunk, self.d_in, self.n_out * self.d_out)
        self._scratch = torch.empty(self.n_in, self.n_out, self.d_out)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """Route input capsules ``(batch, n_in, d_in)`` to output capsules ``(batch, n_out, d_out)``."""
        if u.ndim != 3 or u.shape[1:] != (self.n_in, self.d_in):
            raise ValueError(
                f"ReducedFCCaps: u has shape {tuple(u.shape)}; expected (batch, n_in={self.n_in}, "
                f"d_in={self.d_in})"
            )
        u = u.float()
        return torch.stack([self._route_one(sample) for sample in u])

    def _route_one(self, u: torch.Tensor) -> torch.Tensor:
        """One sample: ``u`` (n_in, d_in) -> squashed output capsules (n_out, d_out)."""
        n_in, n_out, d_out, step = self.n_in, self.n_out, self.d_out, self.chunk
        # int8: row (i, d) of W is q * scale[i, d], so scaling u[i, d] instead is exact
        rows = (u if self.scale is None else u * self.scale).unsqueeze(1)  # (i, 1, d_in)
        u_hat = self._u_hat  # (i, k, z)
        for i0 in range(0, n_in, step):
            i1 = min(n_in, i0 + step)
            weight = self._buffer[: i1 - i0]
            weight.copy_(self.weight[i0:i1])  # the up-cast, into a buffer in cache
            torch.bmm(rows[i0:i1], weight, out=u_hat[i0:i1].view(i1 - i0, 1, -1))
        # FCCaps' routing in float32, each pass over u_hat one vectorised op.
        total = u_hat.view(n_in, -1).sum(dim=0).view(n_out, d_out)  # (k, z)
        logits = torch.mul(u_hat, total, out=self._scratch).sum(dim=-1)  # (i, k): u_hat . total
        c = torch.softmax(logits.mul_(1.0 / math.sqrt(d_out)), dim=1)  # over the output capsules
        c = c.add_(self.prior).t().unsqueeze(1)  # (k, 1, i)
        s = torch.bmm(c, u_hat.transpose(0, 1))  # (k, 1, z): sum_i c[k, i] u_hat[i, k]
        return squash(s.view(n_out, d_out), self.eps)

    def extra_repr(self) -> str:
        return (
            f"n_in={self.n_in}, d_in={self.d_in}, n_out={self.n_out}, d_out={self.d_out}, "
            f"dtype={self.dtype_name}, chunk={self.chunk}"
        )


def _head_modules(model: nn.Module):
    """``(parent, name, module)`` of every direct child outside the trunk ``features``, recursively."""
    trunk = getattr(model, "features", None)
    stack = [model]
    while stack:
        parent = stack.pop()
        for name, child in parent.named_children():
            if child is trunk:
                continue
            yield parent, name, child
            stack.append(child)


def reduce_head(model: nn.Module, dtype: str) -> int:
    """Swap, in place, the head's ``FCCaps`` and ``nn.Linear`` layers for reduced-precision copies.

    Parameters
    ----------
    model : nn.Module
        A :class:`~robustemg.models.WindowModel` (in eval mode, float32, on the CPU: the
        streaming decoder's own copy); its trunk ``features`` is left as it is.
    dtype : {"bfloat16", "float16", "int8"}

    Returns
    -------
    int
        Layers swapped.

    Raises
    ------
    ValueError
        If the head has no ``FCCaps`` or ``nn.Linear`` layer to reduce.
    """
    swaps: list[tuple[nn.Module, str, nn.Module]] = []
    for parent, name, child in _head_modules(model):
        if isinstance(child, FCCaps):
            swaps.append((parent, name, ReducedFCCaps(child, dtype)))
        elif type(child) is nn.Linear:
            swaps.append((parent, name, ReducedLinear(child, dtype)))
    if not swaps:
        raise ValueError(
            f"head_dtype={dtype!r}: {type(model).__name__}'s head has no FCCaps or nn.Linear "
            "layer to store in reduced precision; use head_dtype='float32'"
        )
    for parent, name, module in swaps:
        setattr(parent, name, module)
    return len(swaps)


def head_weight_bytes(model: nn.Module) -> int:
    """Bytes of the parameters and buffers outside the trunk ``features``: what the head reads per window."""
    trunk = getattr(model, "features", None)
    trunk_ids = set() if trunk is None else {id(t) for t in [*trunk.parameters(), *trunk.buffers()]}
    tensors = {id(t): t for t in [*model.parameters(), *model.buffers()] if id(t) not in trunk_ids}
    return sum(t.numel() * t.element_size() for t in tensors.values())
