"""The synthetic subject: a simulator that writes the database's own file format, and
the realism statistics that compare it with real recordings.

Modules: ``realism``, ``synthetic``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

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


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(__import__(module, fromlist=[name]), name)  # a builtin: no importlib to load
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
