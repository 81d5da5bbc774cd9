"""Training on the augmented input space: index-arithmetic datasets, batch loaders, the trainer.

Modules: ``datasets``, ``trainer``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from ..core.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "ItemIndex": "robustemg.training.datasets",
    "WindowDataset": "robustemg.training.datasets",
    "SegmentDataset": "robustemg.training.datasets",
    "SpanDataset": "robustemg.training.datasets",
    "span_starts": "robustemg.training.datasets",
    "BatchLoader": "robustemg.training.datasets",
    "TrainConfig": "robustemg.training.trainer",
    "Trainer": "robustemg.training.trainer",
    "resolve_device": "robustemg.training.trainer",
    "EpochMetrics": "robustemg.training.trainer",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
