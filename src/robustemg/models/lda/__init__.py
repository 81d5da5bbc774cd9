"""The classic baseline: time-domain features per channel, a shrinkage LDA, and its
exact fit on the augmented training space.

Modules: ``features``, ``model``, ``training``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from ...core.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "FEATURE_NAMES": "robustemg.models.lda.features",
    "N_FEATURES": "robustemg.models.lda.features",
    "check_threshold": "robustemg.models.lda.features",
    "window_features": "robustemg.models.lda.features",
    "sliding_features": "robustemg.models.lda.features",
    "grid_features": "robustemg.models.lda.features",
    "patch_features": "robustemg.models.lda.features",
    "keep_vectors": "robustemg.models.lda.features",
    "LDADecoder": "robustemg.models.lda.model",
    "LDAScorer": "robustemg.models.lda.model",
    "check_shrinkage": "robustemg.models.lda.model",
    "clean_grid_features": "robustemg.models.lda.training",
    "fit_lda": "robustemg.models.lda.training",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
