"""robustemg: HD-sEMG gesture decoding that survives electrode dropout.

A tracked reproduction of Tyacke et al., "From Unstable Contacts to Stable
Control: A Deep Learning Paradigm for HD-sEMG in Neurorobotics": a 3D CNN and a
3D Dilated Efficient CapsNet trained on ring-stratified channel-dropout and
electrode-shift augmentation, evaluated under 0-75% electrode dropout.

The package's face: what a researcher uses from plain arrays, one import away
(``import robustemg as rg; rg.evaluate_dropout(...)``; docs/api.md shows the path
arrays -> masks -> model -> protocol). Each name is imported from its stage on
first use, so ``import robustemg`` stays cheap (no torch) and a stage's own
imports never pass through here.
"""

import os as _os

__version__ = "0.1.0"

# MLflow's usage telemetry stays off unless the user turns it on (MLFLOW_DISABLE_TELEMETRY=false).
# Besides sending usage data from a research machine, its client thread, where the
# telemetry endpoint cannot be reached (an offline lab machine, a cluster node), removes
# its session variable from os.environ while the tracking client reads the environment
# for proxies: an HTTP store request then fails with KeyError('_MLFLOW_TELEMETRY_SESSION_ID')
# and the run with it (seen on a demo grid on --workers). Set here, before any robustemg
# module imports mlflow, and inherited by the grid's kernels, workers and server.
_os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    # data: the segments every stage takes
    "Segments": "robustemg.data.segments",
    "ArrayGeometry": "robustemg.data.geometry",
    "window_params": "robustemg.data.windows",
    # preprocessing
    "bandpass": "robustemg.preprocessing.prepare",
    "fit_zscore": "robustemg.preprocessing.prepare",
    "apply_zscore": "robustemg.preprocessing.prepare",
    "rectify": "robustemg.preprocessing.prepare",
    # augmentation: masks and shift patches
    "TEST_RATES": "robustemg.augmentation.masks",
    "TRAIN_RATES": "robustemg.augmentation.masks",
    "PATCH_SIZE": "robustemg.augmentation.masks",
    "MaskBanks": "robustemg.augmentation.masks",
    "make_mask_banks": "robustemg.augmentation.masks",
    "ring_masks": "robustemg.augmentation.masks",
    "training_masks": "robustemg.augmentation.masks",
    "shift_offsets": "robustemg.augmentation.masks",
    "center_offset": "robustemg.augmentation.masks",
    "parse_augmentation": "robustemg.augmentation.masks",
    # models
    "CNN3D": "robustemg.models.cnn3d",
    "CapsNet3D": "robustemg.models.capsnet3d",
    "build_model": "robustemg.models.registry",
    "Decoder": "robustemg.models.decoder",
    "save_model": "robustemg.models.saved",
    "load_model": "robustemg.models.saved",
    "LDADecoder": "robustemg.models.lda.model",
    "fit_lda": "robustemg.models.lda.training",
    # training
    "TrainConfig": "robustemg.training.trainer",
    "Trainer": "robustemg.training.trainer",
    "WindowDataset": "robustemg.training.datasets",
    "SegmentDataset": "robustemg.training.datasets",
    "BatchLoader": "robustemg.training.datasets",
    # evaluation: the dropout protocol and its statistics
    "ProtocolResult": "robustemg.evaluation.protocol",
    "evaluate_dropout": "robustemg.evaluation.protocol",
    "evaluate_dropout_lda": "robustemg.evaluation.lda",
    "compare_rates": "robustemg.evaluation.stats",
    "compare_rates_paired": "robustemg.evaluation.stats",
    "rank_biserial": "robustemg.evaluation.stats",
    # faults: contact faults, the quality monitor, mitigation
    "FAULT_TYPES": "robustemg.faults.injection",
    "inject_fault": "robustemg.faults.injection",
    "QualityThresholds": "robustemg.faults.quality",
    "QualityMonitor": "robustemg.faults.quality",
    "mitigate": "robustemg.faults.mitigation",
    # real time
    "StreamingDecoder": "robustemg.realtime.decoder",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> object:
    """Import ``name`` from its module on first access (PEP 562), then keep it here."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'robustemg' has no attribute {name!r}")
    # __import__ (a builtin) rather than importlib: importing the package stays at one module.
    value = getattr(__import__(module, fromlist=[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
