"""Helpers shared by the model and streaming-decoder tests."""

from __future__ import annotations

import math

import torch
from torch import nn

from robustemg.models import FCCaps


def randomise_(model: nn.Module, seed: int) -> nn.Module:
    """Random batch-norm statistics and larger capsule weights, so outputs are not ~0.

    Untrained capsule lengths nearly tie (~1e-4), which would make equivalence
    tests compare argmaxes of noise; returns the model in eval mode.
    """
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.BatchNorm3d):
                shape = module.running_mean.shape
                module.running_mean.copy_(0.3 * torch.randn(shape, generator=gen))
                module.running_var.copy_(0.5 + torch.rand(shape, generator=gen))
                module.weight.copy_(1 + 0.2 * torch.randn(shape, generator=gen))
                module.bias.copy_(0.2 * torch.randn(shape, generator=gen))
            if isinstance(module, FCCaps):
                # s = sum_i c_i u_hat_i with c_i ~ 1 / n_out: scale so lengths are O(0.1)
                std = 0.5 * module.n_out / math.sqrt(module.n_in * module.d_in)
                module.W.normal_(0.0, std, generator=gen)
                module.b.normal_(0.0, 0.01, generator=gen)
    return model.eval()
