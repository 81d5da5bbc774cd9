"""A finished run's settings and trained weights, read back from MLflow (for ``stream``).

A run records everything needed to rebuild its model: the tags ``grid_file``,
``model``, ``augmentation``, ``subject`` and ``param_hash``, its settings as
flattened parameters, and ``model/model.pt`` (:func:`robustemg.models.load_model`
rebuilds the model from it alone). :func:`run_config`
re-resolves the grid file with the logged settings applied and checks the
result hashes to the run's ``param_hash``, so the model is rebuilt with the
settings it was trained with (not whatever a grid file says today).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..experiment.config import SCHEMA, ConfigError, config_hash, load_run_config
from ..models.saved import MODEL_ARTIFACT

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from mlflow.entities import Run

__all__ = ["STATE_DICT_ARTIFACT", "parse_run_reference", "get_run", "run_config", "download_state_dict"]

#: Where runs logged before models were saved whole (:data:`MODEL_ARTIFACT`) kept their weights.
STATE_DICT_ARTIFACT = "model/state_dict.pt"
_RUN_URI = re.compile(r"^runs:/(?P<id>[0-9a-fA-F]{8,})(?:/(?P<path>.*))?$")
_RUN_ID = re.compile(r"^[0-9a-fA-F]{32}$")


def parse_run_reference(text: str) -> tuple[str, str]:
    """``ID`` or ``runs:/ID[/path]`` -> (run id, artifact path of the saved model).

    Raises
    ------
    ConfigError
        For anything else, naming what was expected.
    """
    text = text.strip()
    match = _RUN_URI.match(text)
    if match:
        return match["id"], (match["path"] or MODEL_ARTIFACT).rstrip("/")
    if _RUN_ID.match(text):
        return text, MODEL_ARTIFACT
    raise ConfigError(f"--run {text!r}: expected a 32-hex-digit MLflow run id or a runs:/<run id>[/path] URI")


def get_run(client: MlflowClient, run_id: str, tracking_uri: str, option: str = "--run") -> Run:
    """The run, or a ConfigError naming ``option`` (the command's flag) and the store when it does not exist there."""
    from mlflow.exceptions import MlflowException

    try:
        return client.get_run(run_id)
    except MlflowException as err:
        raise ConfigError(f"{option} {run_id}: no such run in the store {tracking_uri}") from err


def _logged_settings(run: Run) -> dict[str, Any]:
    """The run's settings parameters (``train.epochs`` ...) as overrides; ``None`` restored."""
    out: dict[str, Any] = {}
    for name, value in run.data.params.items():
        section = name.split(".", 1)[0]
        if "." in name and section in SCHEMA:
            out[name] = None if value == "None" else value
    return out


def run_config(run: Run) -> dict[str, Any]:
    """The resolved config the run was trained with.

    Raises
    ------
    ConfigError
        When the run lacks the tags of a training run, its grid file is gone,
        or the rebuilt settings do not hash to its ``param_hash``.
    """
    tags = run.data.tags
    absent = [t for t in ("grid_file", "model", "augmentation", "subject") if t not in tags]
    if absent:
        raise ConfigError(
            f"run {run.info.run_id}: no tag(s) {absent}; expected a training run (kind=run) made by "
            "`grid`, papermill or `run --track`"
        )
    if not Path(tags["grid_file"]).is_file():
        raise ConfigError(f"run {run.info.run_id}: its grid file {tags['grid_file']} no longer exists")
    cfg = load_run_config(
        tags["grid_file"], model=tags["model"], augmentation=tags["augmentation"],
        subject=int(tags["subject"]), session=int(tags["session"]) if tags.get("session") else None,
        overrides=_logged_settings(run),
    )
    expected = tags.get("param_hash")
    if expected and config_hash(cfg) != expected:
        raise ConfigError(
            f"run {run.info.run_id}: the settings rebuilt from {tags['grid_file']} and the run's "
            f"parameters hash to {config_hash(cfg)}, not the run's param_hash {expected}"
        )
    return cfg


def download_state_dict(client: MlflowClient, run_id: str, artifact_path: str, folder: str | Path | None = None) -> Path:
    """Download the run's weights; returns the local file."""
    from mlflow.exceptions import MlflowException

    from .summary import _quiet_downloads

    folder = Path(folder or tempfile.mkdtemp(prefix="robustemg-stream-"))
    try:
        with _quiet_downloads():
            return Path(client.download_artifacts(run_id, artifact_path, str(folder)))
    except (MlflowException, OSError) as err:
        raise ConfigError(f"run {run_id}: no artifact {artifact_path!r} ({err})") from err
