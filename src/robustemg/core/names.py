"""The model and augmentation names grid files, the CLI, the sources and the registries share (no imports, no torch).

Grid files are checked without importing torch, so the names live here rather
than beside the classes; :data:`robustemg.models.MODELS` maps the network names
to their classes.
"""

from __future__ import annotations

__all__ = ["AUGMENTATIONS", "FAULT_AUGMENTATIONS", "LDA", "MODEL_NAMES", "NETWORK_CLASSES", "NETWORK_NAMES",
           "NETWORK_OPTIONS"]

#: The networks' names, the keys of :data:`robustemg.models.MODELS`.
NETWORK_NAMES = ("cnn3d", "capsnet3d")
#: Their class names, for messages.
NETWORK_CLASSES = {"cnn3d": "CNN3D", "capsnet3d": "CapsNet3D"}
#: The keyword options ``model_options.<network>`` may set: each constructor's keywords less
#: the shape arguments and ``seed``, which the experiment passes itself. Kept here so that
#: ``grid`` checks a grid file (and says "nothing to do") without importing torch;
#: ``tests/test_config.py`` holds them equal to the constructors' signatures.
NETWORK_OPTIONS = {
    "cnn3d": ("width", "time_scale", "activation", "drop_prob", "batch_norm"),
    "capsnet3d": ("width", "time_scale", "drop_prob", "activation"),
}
#: The classic baseline (time-domain features + LDA, :class:`robustemg.models.lda.model.LDADecoder`).
LDA = "lda"
#: Model names accepted by the ``model`` grid axis: the networks and the baseline.
MODEL_NAMES = (*NETWORK_NAMES, LDA)
#: Canonical augmentation specs (``grid.augmentation``): the paper's five rates, the
#: combined and the online augmentation, and the realistic contact faults alone or with the
#: combined zeros (:func:`robustemg.augmentation.masks.parse_augmentation`,
#: :mod:`robustemg.faults.augment`).
AUGMENTATIONS = ("0", "0.1", "0.25", "0.5", "0.75", "combined", "online", "faults", "faults+combined")
#: The augmentations that train on realistic contact faults (they read ``augment.faults``).
FAULT_AUGMENTATIONS = ("faults", "faults+combined")
