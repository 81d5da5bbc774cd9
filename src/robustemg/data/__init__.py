"""Data layer: the shared data model, the database readers, derivation and windows.

The synthetic subject (``robustemg.simulation.synthetic``) writes the database's file
format, so the same loader reads real and synthetic data.
"""

from .fingerprint import fingerprint
from .loader import (
    DatabaseWarning,
    SegmentTable,
    SubjectReader,
    label_runs,
    load_database,
    load_subject,
    open_subject,
    subject_files,
)
from .segments import GRID_NAMES, N_GESTURES, DatabaseError, Segments

__all__ = [
    "DatabaseError",
    "DatabaseWarning",
    "GRID_NAMES",
    "N_GESTURES",
    "SegmentTable",
    "Segments",
    "SubjectReader",
    "fingerprint",
    "label_runs",
    "load_database",
    "load_subject",
    "open_subject",
    "subject_files",
]
