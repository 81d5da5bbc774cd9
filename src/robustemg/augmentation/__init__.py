"""Electrode dropout masks (ring-stratified banks, online masks) and shift patches:
pure functions of rates, seeds and offsets; and the pool of faulted training copies.

Modules: ``masks``, ``faults`` (the pool of faulted training copies; :mod:`robustemg.faults.augment` builds it).

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from ..core.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "TEST_RATES": "robustemg.augmentation.masks",
    "TRAIN_RATES": "robustemg.augmentation.masks",
    "PATCH_SIZE": "robustemg.augmentation.masks",
    "GRID_SIZE": "robustemg.augmentation.masks",
    "MASK_GRIDS": "robustemg.augmentation.masks",
    "ring_index": "robustemg.augmentation.masks",
    "ring_sizes": "robustemg.augmentation.masks",
    "ring_counts": "robustemg.augmentation.masks",
    "n_distinct_masks": "robustemg.augmentation.masks",
    "ring_masks": "robustemg.augmentation.masks",
    "MaskBanks": "robustemg.augmentation.masks",
    "make_mask_banks": "robustemg.augmentation.masks",
    "shift_offsets": "robustemg.augmentation.masks",
    "center_offset": "robustemg.augmentation.masks",
    "default_patch": "robustemg.augmentation.masks",
    "patch_shape": "robustemg.augmentation.masks",
    "resolve_patch": "robustemg.augmentation.masks",
    "resolve_offsets": "robustemg.augmentation.masks",
    "expand_masks": "robustemg.augmentation.masks",
    "AugmentationSpec": "robustemg.augmentation.masks",
    "parse_augmentation": "robustemg.augmentation.masks",
    "training_masks": "robustemg.augmentation.masks",
    "OnlineMasks": "robustemg.augmentation.masks",
    "FaultPool": "robustemg.augmentation.faults",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
