"""The fault protocol of an already finished run, from its logged weights (``faults --run-id``).

The run's settings are rebuilt as :mod:`robustemg.orchestration.run_lookup`
rebuilds them for ``stream`` (its grid file with its logged parameters,
checked against its ``param_hash``), or come from a grid file the user names.
Results are logged **into that run** (``faults/*`` artifacts, ``fault_*``
metrics), beside its dropout results, so the summary finds them where a grid
with a ``faults:`` section puts them; nothing else of the run changes.
"""

from __future__ import annotations

from typing import Any

from ..experiment.config import apply_overrides, load_run_config
from ..experiment.run import load_run_data, make_banks
from ..experiment.tracking import RunLogger, make_client, resolve_tracking_uri
from ..faults.protocol import FaultResult, run_fault_protocol
from ..models import MODEL_ARTIFACT, load_model
from .run_lookup import get_run, run_config

__all__ = ["evaluate_logged_run"]


def evaluate_logged_run(
    run_id: str,
    *,
    params: str | None = None,
    tracking_uri: str | None = None,
    progress: bool = True,
) -> tuple[dict[str, Any], FaultResult]:
    """Run the fault protocol on a finished run's model and log it into that run.

    Parameters
    ----------
    run_id : str
        The MLflow run id of a finished (model, augmentation, subject) run.
    params : str, optional
        A grid file whose settings to use instead of the run's own (for runs
        whose grid file moved); the run's model, augmentation and subject still
        come from its tags.
    tracking_uri : str, optional
        The store (same precedence as for ``grid``).
    progress : bool
        A progress bar over the fault cases.

    Returns
    -------
    (config, FaultResult)

    Raises
    ------
    robustemg.experiment.config.ConfigError
        The run does not exist, is not a training run, or its settings cannot be rebuilt.
    ValueError
        The run has no saved model (``model/model.pt``).
    """
    uri = resolve_tracking_uri(tracking_uri)
    client = make_client(uri)
    run = get_run(client, run_id, uri, option="--run-id")
    if params is None:
        cfg = run_config(run)
    else:
        tags = run.data.tags
        cfg = load_run_config(params, model=tags.get("model", ""), augmentation=tags.get("augmentation", ""),
                              subject=int(tags.get("subject", 0)))
    cfg = apply_overrides(
        cfg,
        {"faults.enabled": True, "faults.augmentations": [cfg["augmentation"]], "faults.models": [cfg["model"]]},
        source=str(params or run.data.tags.get("grid_file", "")),
    )
    model = load_model(f"runs:/{run_id}/{MODEL_ARTIFACT}", tracking_uri=uri)  # ValueError: no model
    if model.name != cfg["model"]:
        raise ValueError(f"run {run_id}: its model file holds a {model.name}, its tags say {cfg['model']}")
    data = load_run_data(cfg)
    logger = RunLogger(client, run_id, owns_run=False, tracking_uri=uri)
    result = run_fault_protocol(cfg, data, model, make_banks(cfg, data.n_grids), logger=logger, progress=progress)
    return cfg, result
