"""The dataset registry: one entry per dataset, the one place a new dataset is added.

``data.source`` in a grid file names an entry; every stage that needs to
know something about the data (its array's geometry, where a subject's file
is, how to read it, what to check before a grid, the contacts behind a
differential recording) asks the entry through :func:`get_source` rather
than testing the name. See ``docs/adding-a-dataset.md``.

Registered here: ``database`` (:mod:`.database`), ``synthetic``
(:mod:`.synthetic`) and ``flexemg`` (:mod:`.flexemg`). A new dataset is a module beside them that subclasses
:class:`Source`, calls :func:`register_source`, and is imported below.
"""

from __future__ import annotations

from . import database, synthetic
from .base import Source, UnknownSourceError, get_source, register_source, source_names

__all__ = [
    "Source",
    "UnknownSourceError",
    "database",
    "flexemg",
    "get_source",
    "register_source",
    "source_names",
    "synthetic",
]

# Registered after the built-in two (source_names() keeps the registration order).
from . import flexemg  # noqa: E402
