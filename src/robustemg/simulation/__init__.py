"""The synthetic subject: a simulator that writes the database's own file format, and
the realism statistics that compare it with real recordings.

Modules: ``realism``, ``synthetic``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from ..core.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "FLEXEMG_FS": "robustemg.simulation.realism",
    "RealArray": "robustemg.simulation.realism",
    "contact_problems": "robustemg.simulation.realism",
    "flexemg_folder": "robustemg.simulation.realism",
    "kurtosis": "robustemg.simulation.realism",
    "neighbour_correlations": "robustemg.simulation.realism",
    "read_flexemg": "robustemg.simulation.realism",
    "spectrum_figures": "robustemg.simulation.realism",
    "SIMULATOR_VERSION": "robustemg.simulation.synthetic",
    "SETTINGS_ATTRIBUTE": "robustemg.simulation.synthetic",
    "default_seed": "robustemg.simulation.synthetic",
    "RECORDINGS": "robustemg.simulation.synthetic",
    "VOLUME_CONDUCTORS": "robustemg.simulation.synthetic",
    "ensure_subject_file": "robustemg.simulation.synthetic",
    "written_by_simulator": "robustemg.simulation.synthetic",
    "file_contacts": "robustemg.simulation.synthetic",
    "monopolar_contacts": "robustemg.simulation.synthetic",
    "monopolar_segments": "robustemg.simulation.synthetic",
    "recording_settings": "robustemg.simulation.synthetic",
    "settings_geometry": "robustemg.simulation.synthetic",
    "simulate_recording": "robustemg.simulation.synthetic",
    "write_subject_file": "robustemg.simulation.synthetic",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
