"""The switch between the models' fast inference formulations and PyTorch's own modules.

The fast paths (:func:`robustemg.models.fastconv.conv3d` for the trunk's Conv3d
layers, :class:`robustemg.models.FCCaps`' no-grad routing) are exact reformulations;
turning them off sends every layer through its module's ``forward`` and the routing
through its autograd path. References and benchmarks compare against that, so the
switch is a context manager that always restores the previous state.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["fast_paths", "fast_paths_enabled"]

_enabled = True


def fast_paths_enabled() -> bool:
    """Whether the fast formulations are in use (True unless inside ``fast_paths(False)``)."""
    return _enabled


@contextmanager
def fast_paths(enabled: bool = False) -> Iterator[None]:
    """Turn the models' fast inference paths on or off inside a ``with`` block.

    Parameters
    ----------
    enabled : bool
        False (the default) runs every trunk layer through its own ``Conv3d.forward``
        and FCCaps through its autograd routing; True the fast formulations.

    Notes
    -----
    The previous state is restored on exit, also when the block raises. The switch is
    process-wide (not per thread): do not flip it while another thread runs a model.

    Examples
    --------
    >>> from robustemg.models import fast_paths, fast_paths_enabled
    >>> with fast_paths(enabled=False):
    ...     fast_paths_enabled()
    False
    >>> fast_paths_enabled()
    True
    """
    if not isinstance(enabled, bool):
        raise TypeError(f"fast_paths(enabled={enabled!r}): expected True or False")
    global _enabled
    previous, _enabled = _enabled, enabled
    try:
        yield
    finally:
        _enabled = previous
