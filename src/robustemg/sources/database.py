"""The paper's database (Malesevic et al. 2021): 20 subjects, two 8 x 8 differential grids at 2048 Hz."""

from __future__ import annotations

import numpy as np

from ..data.geometry import DATABASE_GEOMETRY, ArrayGeometry
from .base import Data, Source, register_source

__all__ = ["DatabaseSource", "N_SUBJECTS"]

#: Subjects in the database (``s1.mat`` .. ``s20.mat``).
N_SUBJECTS = 20


class DatabaseSource(Source):
    """``data.source: database``: ``s<N>.mat`` in ``data.folder`` (else ``$ROBUSTEMG_DATA``).

    The array is :data:`robustemg.data.geometry.DATABASE_GEOMETRY`: the
    extensor and flexor grids, single differential with the channel index
    column-major on each grid (an assumption the files cannot confirm, see
    :mod:`robustemg.data.derivation`). Models predict all 65 gestures,
    whether or not a subject's file holds each.
    """

    name = "database"
    description = "the paper's database: s1.mat..s20.mat, two 8x8 differential grids at 2048 Hz"
    folder_env = "ROBUSTEMG_DATA"
    recorded = True

    def geometry(self, data: Data, subject: int | None = None) -> ArrayGeometry:
        return DATABASE_GEOMETRY

    def subjects(self, data: Data) -> tuple[int, ...]:
        return tuple(range(1, N_SUBJECTS + 1))

    def n_classes(self, data: Data, gestures: np.ndarray) -> int:
        from ..data.segments import N_GESTURES

        return N_GESTURES

    def check_settings(self, data: Data) -> str | None:
        import os

        if not (data.get("folder") or os.environ.get("ROBUSTEMG_DATA")):
            return (
                "'data.source' is 'database' but neither 'data.folder' nor $ROBUSTEMG_DATA "
                "names the folder with s1.mat..s20.mat"
            )
        return None


register_source(DatabaseSource())
