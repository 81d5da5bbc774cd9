"""One run of a grid: the settings (grid files, their checks), the data pre-flight,
the steps of one run and its MLflow tracking.

Modules: ``config``, ``grid_checks``, ``preflight``, ``run``, ``tracking``.

The public names of its modules are exported here lazily (PEP 562): importing one
module of this package does not load its neighbours (grid checks stay free of torch).
"""

from ..core.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first access).
_EXPORTS: dict[str, str] = {
    "ConfigError": "robustemg.experiment.config",
    "RunKey": "robustemg.experiment.config",
    "run_key": "robustemg.experiment.config",
    "Grid": "robustemg.experiment.config",
    "StatsSettings": "robustemg.experiment.config",
    "SCHEMA": "robustemg.experiment.config",
    "default_config": "robustemg.experiment.config",
    "validate_config": "robustemg.experiment.config",
    "apply_overrides": "robustemg.experiment.config",
    "config_hash": "robustemg.experiment.config",
    "load_grid": "robustemg.experiment.config",
    "load_run_config": "robustemg.experiment.config",
    "GridFileError": "robustemg.experiment.grid_checks",
    "load_grid_yaml": "robustemg.experiment.grid_checks",
    "check_axes_unique": "robustemg.experiment.grid_checks",
    "check_name": "robustemg.experiment.grid_checks",
    "check_tracking_uri": "robustemg.experiment.grid_checks",
    "check_run_config": "robustemg.experiment.grid_checks",
    "check_grid": "robustemg.experiment.grid_checks",
    "check_pair": "robustemg.experiment.grid_checks",
    "check_yaml_shape": "robustemg.experiment.grid_checks",
    "DataCheckError": "robustemg.experiment.preflight",
    "foreign_synthetic_targets": "robustemg.experiment.preflight",
    "grid_data_files": "robustemg.experiment.preflight",
    "check_subject_header": "robustemg.experiment.preflight",
    "check_grid_data": "robustemg.experiment.preflight",
    "RunData": "robustemg.experiment.run",
    "RunResult": "robustemg.experiment.run",
    "subject_path": "robustemg.experiment.run",
    "run_geometry": "robustemg.experiment.run",
    "run_patch": "robustemg.experiment.run",
    "run_offsets": "robustemg.experiment.run",
    "load_run_data": "robustemg.experiment.run",
    "make_banks": "robustemg.experiment.run",
    "make_model": "robustemg.experiment.run",
    "build_loaders": "robustemg.experiment.run",
    "train_model": "robustemg.experiment.run",
    "evaluate_model": "robustemg.experiment.run",
    "run_experiment": "robustemg.experiment.run",
    "log_run": "robustemg.experiment.run",
    "run_faults": "robustemg.experiment.run",
    "SAVED_VIEW_PREFIX": "robustemg.experiment.tracking",
    "ACCURACY_VIEW": "robustemg.experiment.tracking",
    "SUMMARY_VIEW": "robustemg.experiment.tracking",
    "saved_view_value": "robustemg.experiment.tracking",
    "accuracy_view_state": "robustemg.experiment.tracking",
    "summary_view_state": "robustemg.experiment.tracking",
    "set_saved_view": "robustemg.experiment.tracking",
    "set_accuracy_view": "robustemg.experiment.tracking",
    "quiet_artifact_downloads": "robustemg.experiment.tracking",
    "TERMINAL_STATUSES": "robustemg.experiment.tracking",
    "StoreError": "robustemg.experiment.tracking",
    "store_operation": "robustemg.experiment.tracking",
    "store_advice": "robustemg.experiment.tracking",
    "default_tracking_uri": "robustemg.experiment.tracking",
    "absolute_sqlite": "robustemg.experiment.tracking",
    "resolve_tracking_uri": "robustemg.experiment.tracking",
    "artifact_root": "robustemg.experiment.tracking",
    "ui_command": "robustemg.experiment.tracking",
    "has_credentials": "robustemg.experiment.tracking",
    "make_client": "robustemg.experiment.tracking",
    "sqlite_db_path": "robustemg.experiment.tracking",
    "mask_credentials": "robustemg.experiment.tracking",
    "uri_password": "robustemg.experiment.tracking",
    "safe_name": "robustemg.experiment.tracking",
    "search_all_runs": "robustemg.experiment.tracking",
    "get_or_create_experiment": "robustemg.experiment.tracking",
    "runs_table_url": "robustemg.experiment.tracking",
    "EXPERIMENT_KIND_TAG": "robustemg.experiment.tracking",
    "EXPERIMENT_KIND": "robustemg.experiment.tracking",
    "git_tags": "robustemg.experiment.tracking",
    "flatten_params": "robustemg.experiment.tracking",
    "search_runs_frame": "robustemg.experiment.tracking",
    "RunLogger": "robustemg.experiment.tracking",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
