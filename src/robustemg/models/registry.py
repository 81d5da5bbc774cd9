"""The decoders by name: what grid files, the CLI and saved models call them."""

from __future__ import annotations

from typing import Any

from ..core.names import NETWORK_NAMES
from .base import WindowModel
from .capsnet3d import CapsNet3D
from .cnn3d import CNN3D
from .lda.model import LDADecoder

__all__ = ["DECODERS", "MODELS", "build_model"]

#: Model classes by the names grid files and the CLI use (:data:`robustemg.core.names.NETWORK_NAMES`).
MODELS: dict[str, type[WindowModel]] = dict(zip(NETWORK_NAMES, (CNN3D, CapsNet3D), strict=True))
#: Every decoder class by its registry name (:data:`robustemg.core.names.MODEL_NAMES`), the LDA included.
DECODERS: dict[str, type[WindowModel] | type[LDADecoder]] = {
    cls.name: cls for cls in (CNN3D, CapsNet3D, LDADecoder)
}


def build_model(name: str, **kwargs: Any) -> Any:
    """Build the decoder called ``name`` ("cnn3d", "capsnet3d" or "lda") with keyword ``kwargs``.

    Returns
    -------
    CNN3D, CapsNet3D or LDADecoder (each a :class:`~robustemg.models.decoder.Decoder`)

    Raises
    ------
    ValueError
        If ``name`` is not a key of :data:`DECODERS`.
    """
    if name not in DECODERS:
        raise ValueError(f"model name {name!r} is unknown; expected one of {sorted(DECODERS)}")
    return DECODERS[name](**kwargs)
