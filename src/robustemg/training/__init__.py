"""Training on the augmented input space: index-arithmetic datasets, batch loaders, the trainer.

Modules: ``datasets``, ``trainer``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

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


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(__import__(module, fromlist=[name]), name)  # a builtin: no importlib to load
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
