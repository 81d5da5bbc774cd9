"""The paper's preparation: band-pass, z-score fitted on training repetitions,
rectification, and the chunked load-and-prepare of a subject.

Modules: ``prepare``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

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


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(__import__(module, fromlist=[name]), name)  # a builtin: no importlib to load
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
