"""Data layer: the shared data model, the database loader and the synthetic subject."""

from .segments import GRID_NAMES, N_GESTURES, DatabaseError, Segments

__all__ = ["DatabaseError", "Segments", "N_GESTURES", "GRID_NAMES"]
