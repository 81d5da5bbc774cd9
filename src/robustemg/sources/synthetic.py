"""The synthetic subject: the simulator writes database-format files the loader reads like real ones."""

from __future__ import annotations

import inspect
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..data.geometry import ArrayGeometry
from .base import Data, Source, register_source

__all__ = ["SyntheticSource", "synthetic_cache_folder", "simulator_geometry"]


def synthetic_cache_folder(data: Data) -> Path:
    """Where synthetic subject files are cached: ``data.folder``, else $ROBUSTEMG_SYNTHETIC_CACHE, else data/synthetic."""
    from ..core.paths import repo_root

    # The cache's place is not part of a run's settings (the files are a function of
    # data.synthetic), so the environment may move it without making runs stale.
    default = os.environ.get("ROBUSTEMG_SYNTHETIC_CACHE") or repo_root() / "data" / "synthetic"
    folder = Path(data.get("folder") or default).expanduser()
    return folder if folder.is_absolute() else repo_root() / folder


def simulator_geometry(options: dict[str, Any]) -> ArrayGeometry:
    """The array :func:`robustemg.simulation.synthetic.simulate_recording` writes with ``options``.

    See :func:`robustemg.simulation.synthetic.settings_geometry`.
    """
    from ..simulation.synthetic import settings_geometry

    return settings_geometry(0, **options)


class SyntheticSource(Source):
    """``data.source: synthetic``: subjects simulated from ``data.synthetic`` and cached.

    ``data.synthetic`` holds keyword arguments of
    :func:`robustemg.simulation.synthetic.simulate_recording` (the array's shape,
    recording, fs, gestures, ...); files are cached as ``s<N>.mat`` in
    :func:`synthetic_cache_folder` and never written over a file the
    simulator did not write. Models predict the gestures the subject has.
    """

    name = "synthetic"
    description = "simulated subjects (settings under data.synthetic), cached in data.folder"
    options_key = "synthetic"
    recorded = False

    def geometry(self, data: Data, subject: int | None = None) -> ArrayGeometry:
        return simulator_geometry(dict(data.get("synthetic") or {}))

    def check_options(self, options: Any) -> str | None:
        """Check ``data.synthetic`` against the simulator (``recording``, ``n_gestures``, ...)."""
        from ..simulation.synthetic import (
            recording_settings,  # the simulator imports nothing from config
        )

        try:
            recording_settings(0, **options)
            simulator_geometry(dict(options))
        except (TypeError, ValueError) as error:
            return f"settings of simulate_recording ({error})"
        return None

    def check_run(self, data: Data) -> str | None:
        from ..simulation.synthetic import simulate_recording

        # Unknown or invalid simulator keys are refused by config's own check of
        # data.synthetic (against the simulator); here only the cross-field rule.
        options = data.get("synthetic") or {}
        default = inspect.signature(simulate_recording).parameters["movement_s"].default
        movement = float(options.get("movement_s", default))
        if "duration_s" in data and data["duration_s"] > movement:
            return (
                f"'data.duration_s' = {data['duration_s']} is longer than a movement "
                f"('data.synthetic.movement_s' = {movement:g})"
            )
        return None

    def folder(self, data: Data) -> Path:
        return synthetic_cache_folder(data)

    def ensure_subject_file(self, data: Data, subject: int, session: str | None = None) -> Path:
        """The cached file, simulated first unless it exists with the same settings.

        Raises
        ------
        FileExistsError
            The cache's ``s<N>.mat`` exists and the simulator did not write it
            (e.g. ``data.folder`` points at the real database): it is never overwritten.
        """
        from ..simulation.synthetic import ensure_subject_file

        return ensure_subject_file(self.folder(data), int(subject), **dict(data.get("synthetic") or {}))

    def preflight_files(self, data: Data, subject: int) -> list[Path]:
        return []  # the runs simulate their subjects; nothing to read beforehand

    def blocked_target(self, data: Data, subject: int) -> Path | None:
        """The cache file, if it exists and the simulator did not write it (a recording?)."""
        from ..simulation.synthetic import written_by_simulator

        path = self.subject_file(data, subject)
        if (path.exists() or path.is_symlink()) and not (path.is_file() and written_by_simulator(path)):
            return path
        return None

    def raw_contacts(self, data: Data, path: str | os.PathLike, raw_test: Any) -> np.ndarray | None:
        """The contacts behind a differential subject's test segments, simulated again and checked.

        The contacts are simulated from the settings the file stores; their
        derivation must give exactly ``raw_test``'s channels, else the file is
        not what its settings say (a ValueError naming it). None for a file the
        simulator (at this version) did not write.
        """
        from ..data.derivation import differentiate
        from ..data.loader import open_subject
        from ..simulation.synthetic import file_contacts

        geometry = self.geometry(data)
        with open_subject(path, duration_s=data["duration_s"], context_s=data["context_s"],
                          labels=data["labels"], geometry=geometry) as reader:
            table = reader.table  # where the segments lie in the file (no signal read)
        index = np.flatnonzero(np.isin(table.repetition, np.unique(raw_test.repetition)))
        if index.size != raw_test.n_segments or not np.array_equal(table.gesture[index], raw_test.gesture):
            raise ValueError(f"raw_test: {raw_test.n_segments} segments that are not {path}'s test repetitions in file order")
        contacts = file_contacts(path, table.first[index], table.n_samples)
        if contacts is None:
            return None
        channel_order = geometry.channel_order or "column-major"
        order = channel_order if isinstance(channel_order, str) else np.asarray(channel_order)
        if contacts.shape != raw_test.emg.shape or not np.array_equal(
            differentiate(contacts, channel_order=order), raw_test.emg
        ):
            raise ValueError(
                f"{path}: the contacts simulated from the file's stored settings do not derive to its "
                "channels (a file edited after it was written?); delete it to have it generated again"
            )
        return contacts


register_source(SyntheticSource())
