"""The project's base layer: helpers every other subpackage may use (it imports none of them).

Modules: ``lazy`` (the stages' lazy exports), ``names``, ``paths``, ``validation``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from .lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "AUGMENTATIONS": "robustemg.core.names",
    "FAULT_AUGMENTATIONS": "robustemg.core.names",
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


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
