"""The paper's preparation: band-pass, z-score fitted on training repetitions,
rectification, and the chunked load-and-prepare of a subject.

Modules: ``prepare``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from ..core.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "PreparedSubject": "robustemg.preprocessing.prepare",
    "apply_zscore": "robustemg.preprocessing.prepare",
    "bandpass": "robustemg.preprocessing.prepare",
    "bandpass_sos": "robustemg.preprocessing.prepare",
    "filter_sos": "robustemg.preprocessing.prepare",
    "fit_zscore": "robustemg.preprocessing.prepare",
    "load_prepared_subject": "robustemg.preprocessing.prepare",
    "notch_sos": "robustemg.preprocessing.prepare",
    "rectify": "robustemg.preprocessing.prepare",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
