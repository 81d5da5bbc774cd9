"""The dropout test protocol (networks and the LDA baseline) and the significance
statistics of the accuracy drop.

Modules: ``lda``, ``protocol``, ``stats``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from ..core.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "evaluate_dropout_lda": "robustemg.evaluation.lda",
    "ProtocolResult": "robustemg.evaluation.protocol",
    "evaluate_dropout": "robustemg.evaluation.protocol",
    "check_patch_inputs": "robustemg.evaluation.protocol",
    "UNIT_SUBJECT": "robustemg.evaluation.stats",
    "UNIT_MASK": "robustemg.evaluation.stats",
    "UNITS": "robustemg.evaluation.stats",
    "TEST_MANN_WHITNEY": "robustemg.evaluation.stats",
    "TEST_WILCOXON": "robustemg.evaluation.stats",
    "TESTS": "robustemg.evaluation.stats",
    "EXACT_MAX_N": "robustemg.evaluation.stats",
    "WILCOXON_EXACT_MAX_N": "robustemg.evaluation.stats",
    "METHOD_ALL_EQUAL": "robustemg.evaluation.stats",
    "METHOD_ASYMPTOTIC": "robustemg.evaluation.stats",
    "METHOD_EXACT": "robustemg.evaluation.stats",
    "METHOD_PERMUTATION": "robustemg.evaluation.stats",
    "COMPARISON_COLUMNS": "robustemg.evaluation.stats",
    "PAIRED_COLUMNS": "robustemg.evaluation.stats",
    "compare_rates": "robustemg.evaluation.stats",
    "compare_rates_paired": "robustemg.evaluation.stats",
    "mann_whitney_min_p": "robustemg.evaluation.stats",
    "wilcoxon_min_p": "robustemg.evaluation.stats",
    "min_p": "robustemg.evaluation.stats",
    "marker": "robustemg.evaluation.stats",
    "rank_biserial": "robustemg.evaluation.stats",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
