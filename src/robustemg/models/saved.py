"""Saved models: one self-describing file per model, rebuilt without the grid file.

:func:`save_model` writes :func:`robustemg.models.decoder.model_payload` (format,
registry name, hyper-parameters, ``state_dict``) with ``torch.save``;
:func:`load_model` reads such a file, or the one a training run logged
(``runs:/<run id>[/artifact path]``, default ``model/model.pt``), and returns the
model with its weights, in eval mode. Files load with ``weights_only=True``: no code
is unpickled.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Any

import torch

from .decoder import MODEL_FORMAT, Decoder, model_payload
from .registry import DECODERS, build_model

__all__ = ["MODEL_ARTIFACT", "save_model", "load_model", "model_from_payload", "parse_runs_uri"]

#: Where a training run logs its model (:meth:`robustemg.experiment.tracking.RunLogger.log_model`).
MODEL_ARTIFACT = "model/model.pt"
_RUNS_URI = re.compile(r"^runs:/(?P<id>[0-9a-fA-F]{8,})(?:/(?P<path>.*))?$")


def save_model(model: Decoder, path: str | os.PathLike) -> Path:
    """Write ``model`` (name, hyper-parameters, weights on CPU) to ``path``; returns it."""
    path = Path(path)
    torch.save(model_payload(model), path)
    return path


def parse_runs_uri(text: str) -> tuple[str, str] | None:
    """``runs:/ID[/path]`` -> (run id, artifact path, default :data:`MODEL_ARTIFACT`); else None."""
    match = _RUNS_URI.match(text.strip())
    if match is None:
        return None
    return match["id"], (match["path"] or MODEL_ARTIFACT).rstrip("/")


def model_from_payload(payload: Any, source: str) -> Decoder:
    """The model a :func:`~robustemg.models.decoder.model_payload` dict describes.

    Raises
    ------
    ValueError
        Naming ``source``: not a saved model (a bare ``state_dict`` included), an
        unknown model name, hyper-parameters the class refuses, or weights that do
        not fit them.
    """
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        if isinstance(payload, dict) and payload and all(hasattr(v, "shape") for v in payload.values()):
            raise ValueError(
                f"{source}: a bare state_dict (no model name or hyper-parameters); expected a model "
                f"saved by robustemg.models.save_model (format {MODEL_FORMAT!r})"
            )
        raise ValueError(
            f"{source}: not a saved robustemg model (expected a dict with format {MODEL_FORMAT!r}, "
            f"found {type(payload).__name__})"
        )
    name, hparams, state = payload.get("name"), payload.get("hparams"), payload.get("state_dict")
    if name not in DECODERS:
        raise ValueError(f"{source}: model name {name!r} is unknown; expected one of {sorted(DECODERS)}")
    if not isinstance(hparams, dict) or not isinstance(state, dict):
        raise ValueError(f"{source}: 'hparams' and 'state_dict' must be dicts")
    model = build_model(name, **hparams)
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        raise ValueError(f"{source}: the weights do not fit {name}({hparams}): {lines[-1]}") from err
    model.eval()
    return model


def load_model(
    path_or_uri: str | os.PathLike, *, tracking_uri: str | None = None
) -> Decoder:
    """Rebuild a saved model from a file or a run's ``runs:/`` URI.

    Parameters
    ----------
    path_or_uri : str or path
        A file written by :func:`save_model`, an LDA's ``.npz``
        (:meth:`~robustemg.models.lda.model.LDADecoder.save_npz`), or ``runs:/<run
        id>[/artifact path]`` (default :data:`MODEL_ARTIFACT`).
    tracking_uri : str, optional
        The MLflow store of a ``runs:/`` URI (default: MLflow's current tracking URI).

    Returns
    -------
    Decoder
        CNN3D, CapsNet3D or LDADecoder with the saved weights, in eval mode, on CPU.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        The run or its artifact does not exist, or the file is not a saved model.
    """
    text = os.fspath(path_or_uri)
    runs = parse_runs_uri(text) if isinstance(text, str) else None
    if runs is not None:
        with tempfile.TemporaryDirectory(prefix="robustemg-model-") as tmp:
            path = _download(runs[0], runs[1], tmp, tracking_uri)
            return _load_file(path, source=text)
    path = Path(text)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model file")
    return _load_file(path, source=str(path))


def _load_file(path: Path, source: str) -> Decoder:
    if path.suffix == ".npz":
        from .lda.model import LDADecoder

        return LDADecoder.load_npz(path).eval()
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises UnpicklingError, RuntimeError, EOFError for bad files
        first = str(err).strip().splitlines()[0][:160] if str(err).strip() else ""
        raise ValueError(f"{source}: not a file saved with torch.save ({type(err).__name__}: {first})") from err
    return model_from_payload(payload, source)


def _download(run_id: str, artifact: str, folder: str, tracking_uri: str | None) -> Path:
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    client = MlflowClient(tracking_uri=tracking_uri)
    try:
        client.get_run(run_id)
    except MlflowException as err:
        raise ValueError(f"runs:/{run_id}: no such run in the store {client.tracking_uri}") from err
    try:
        return Path(client.download_artifacts(run_id, artifact, folder))
    except (MlflowException, OSError) as err:
        hint = (
            " (runs logged before models were saved whole keep model/state_dict.pt: stream it "
            "with --model-state, --model and --params)" if artifact == MODEL_ARTIFACT else ""
        )
        raise ValueError(f"runs:/{run_id}: no artifact {artifact!r}{hint}") from err
