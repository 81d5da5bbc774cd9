"""The two decoders of the paper, fully convolutional in time.

``CNN3D`` (the conventional baseline) and ``CapsNet3D`` (the proposed 3D Dilated
Efficient CapsNet) take windows ``(batch, n_grids, n_times, 6, 6)`` and return scores
``(batch, n_outputs)``; ``forward_windows`` scores every sliding window of whole
segments from one trunk pass. ``LDADecoder`` is the classic baseline; all three are
:class:`~robustemg.models.decoder.Decoder` s. ``build_model(name, **kwargs)`` builds
one by name, ``save_model`` / ``load_model`` write and rebuild one from a file or a
``runs:/`` URI (name and hyper-parameters travel with the weights);
``fast_paths(enabled=False)`` runs them through PyTorch's own modules instead of the
exact fast formulations (the reference that tests and benchmarks compare against).
"""

from __future__ import annotations

from .base import PATCH_SIZE, WindowModel, time_scale_for
from .capsnet3d import CapsNet3D
from .capsules import FCCaps, margin_loss, squash
from .cnn3d import CNN3D
from .decoder import Decoder
from .lda.model import LDADecoder
from .registry import DECODERS, MODELS, build_model
from .saved import MODEL_ARTIFACT, load_model, save_model
from .switches import fast_paths, fast_paths_enabled

__all__ = [
    "DECODERS",
    "MODELS",
    "MODEL_ARTIFACT",
    "Decoder",
    "LDADecoder",
    "load_model",
    "save_model",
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
