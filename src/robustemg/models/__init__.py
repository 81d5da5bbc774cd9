"""The two decoders of the paper, fully convolutional in time.

``CNN3D`` (the conventional baseline) and ``CapsNet3D`` (the proposed 3D Dilated
Efficient CapsNet) take windows ``(batch, n_grids, n_times, 6, 6)`` and return scores
``(batch, n_outputs)``; ``forward_windows`` scores every sliding window of whole
segments from one trunk pass. ``build_model(name, **kwargs)`` builds one by name;
``fast_paths(enabled=False)`` runs them through PyTorch's own modules instead of the
exact fast formulations (the reference that tests and benchmarks compare against).
"""

from __future__ import annotations

from typing import Any

from ..names import NETWORK_NAMES
from .base import PATCH_SIZE, WindowModel, time_scale_for
from .capsnet3d import CapsNet3D
from .capsules import FCCaps, margin_loss, squash
from .cnn3d import CNN3D
from .switches import fast_paths, fast_paths_enabled

__all__ = [
    "MODELS",
    "PATCH_SIZE",
    "CNN3D",
    "CapsNet3D",
    "FCCaps",
    "WindowModel",
    "build_model",
    "fast_paths",
    "fast_paths_enabled",
    "margin_loss",
    "squash",
    "time_scale_for",
]

#: Model classes by the names grid files and the CLI use (:data:`robustemg.names.NETWORK_NAMES`).
MODELS: dict[str, type[WindowModel]] = dict(zip(NETWORK_NAMES, (CNN3D, CapsNet3D), strict=True))


def build_model(name: str, **kwargs: Any) -> WindowModel:
    """Build the model called ``name`` ("cnn3d" or "capsnet3d") with keyword ``kwargs``.

    Raises
    ------
    ValueError
        If ``name`` is not a key of :data:`MODELS`.
    """
    if name not in MODELS:
        raise ValueError(f"model name {name!r} is unknown; expected one of {sorted(MODELS)}")
    return MODELS[name](**kwargs)
