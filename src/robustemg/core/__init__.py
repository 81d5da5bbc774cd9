"""The project's base layer: helpers every other subpackage may use (it imports none of them).

Modules: ``names``, ``paths``, ``validation``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "AUGMENTATIONS": "robustemg.core.names",
    "LDA": "robustemg.core.names",
    "MODEL_NAMES": "robustemg.core.names",
    "NETWORK_NAMES": "robustemg.core.names",
    "repo_root": "robustemg.core.paths",
    "ValidationError": "robustemg.core.validation",
    "check_option": "robustemg.core.validation",
    "check_int": "robustemg.core.validation",
    "check_range": "robustemg.core.validation",
    "check_unique": "robustemg.core.validation",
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
