"""Checks of a grid file beyond each key's type: what would fail once per run, or silently.

:func:`load_grid_yaml` refuses duplicate YAML keys (PyYAML keeps the last one
without a word); :func:`check_grid` runs after the schema's per-key checks and
refuses, naming the file and the key, values that are well-typed but cannot
work: repeated grid values, a ``name`` that is not a plain folder name,
non-finite numbers, absurd counts, more masks than exist at a rate, windows
longer than the segment or steps of 0 samples, a band edge at or above
Nyquist, a device this machine lacks, keyword options the model or the
synthetic generator does not take, a segment longer than a synthetic
movement, and a ``file://`` tracking URI. Each rule reads only the keys it
names, so sections and keys added later pass untouched.
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Mapping
from typing import Any

import yaml

__all__ = ["GridFileError", "load_grid_yaml", "check_axes_unique", "check_name", "check_tracking_uri",
           "check_run_config", "check_grid"]

#: Upper bounds of counts beyond which a value is a typo, not a setting.
COUNT_LIMITS = {
    ("train", "epochs"): 100_000,
    # The paper uses 6 and 30; every test mask is a full evaluation pass per rate and offset.
    ("augment", "n_train_masks"): 1_000,
    ("augment", "n_test_masks"): 1_000,
}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._ -]*$")
# Arguments the experiment passes itself, never from model_options / data.synthetic.
_SUPPLIED = {"self", "n_grids", "n_times", "n_outputs", "seed"}


class GridFileError(ValueError):
    """Raised through :class:`robustemg.config.ConfigError` by the callers (kept cycle-free)."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """A SafeLoader that refuses a mapping with the same key twice."""


def _construct_unique(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        line = key_node.start_mark.line + 1
        if key in seen:
            raise GridFileError(f"duplicate key {key!r} on lines {seen[key]} and {line} (YAML keeps only the last)")
        seen[key] = line
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique)


def load_grid_yaml(text: str) -> Any:
    """``yaml.safe_load`` that raises :class:`GridFileError` on a duplicate key."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass


def check_axes_unique(raw_grid: Mapping[str, Any]) -> None:
    """Each grid axis lists each value once (a repeat would run, or schedule, one key twice)."""
    for axis, values in raw_grid.items():
        if isinstance(values, list):
            seen = [str(v) for v in values]
            repeats = sorted({v for v in seen if seen.count(v) > 1})
            if repeats:
                raise GridFileError(f"'grid.{axis}' lists {repeats} more than once; list each value once")


def check_name(name: Any) -> None:
    """The experiment name is a plain string usable as one folder name."""
    if name is None:
        return
    if not isinstance(name, str):
        raise GridFileError(f"'name' = {name!r}: expected a string (the experiment name)")
    if name.strip() in (".", "..") or not _NAME.match(name) or name != name.strip():
        raise GridFileError(
            f"'name' = {name!r}: expected a plain name (letters, digits, '.', '_', '-', spaces; not "
            "'.' or '..', no '/'): it names the experiment and the outputs/<name>/ folder"
        )


def check_tracking_uri(uri: Any, key: str = "tracking_uri") -> None:
    """A tracking URI the project can use: SQLite, http(s), or a database URL; never ``file:``."""
    if uri is None:
        return
    if not isinstance(uri, str) or not uri.strip():
        raise GridFileError(f"'{key}' = {uri!r}: expected a URI string")
    if uri.startswith("file:") or "://" not in uri:
        raise GridFileError(
            f"'{key}' = {uri!r}: file stores are not supported (MLflow's file store is deprecated and "
            "the grid's run search needs a database); use sqlite:///path/mlflow.db or http://HOST:PORT"
        )


def _walk_numbers(node: Any, dotted: str):
    if isinstance(node, Mapping):
        for key, value in node.items():
            yield from _walk_numbers(value, f"{dotted}.{key}" if dotted else str(key))
    elif isinstance(node, list | tuple):
        for i, value in enumerate(node):
            yield from _walk_numbers(value, f"{dotted}[{i}]")
    elif isinstance(node, float):
        yield dotted, node


def _keyword_names(func: Any) -> set[str] | None:
    """Keyword arguments ``func`` takes, or None when it takes ``**kwargs`` (anything goes)."""
    params = inspect.signature(func).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params} - _SUPPLIED


def _check_options(options: Any, accepted: set[str] | None, key: str, what: str) -> None:
    if accepted is None or not isinstance(options, Mapping):
        return
    unknown = sorted(set(options) - accepted)
    if unknown:
        raise GridFileError(f"'{key}' has unknown option(s) {unknown}; {what} takes {sorted(accepted)}")


def _data_fs(cfg: Mapping[str, Any]) -> float | None:
    """The sampling rate a run will see: the synthetic generator's, or the database's."""
    data = cfg.get("data", {})
    if data.get("source") == "synthetic":
        from .data.synthetic import simulate_recording

        default = inspect.signature(simulate_recording).parameters["fs"].default
        return float((data.get("synthetic") or {}).get("fs", default))
    if data.get("source") == "database":
        from .data.loader import DATABASE_FS

        return DATABASE_FS
    return None


def _check_device(device: Any) -> None:
    if not isinstance(device, str) or device in ("auto", "cpu"):
        return
    import torch

    match = re.fullmatch(r"cuda(?::(\d+))?", device)
    if match:
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(match[1] or 0)
        if index >= count:
            have = f"{count} CUDA device(s)" if count else "no CUDA device"
            raise GridFileError(f"'train.device' = {device!r}: this machine has {have}; use 'auto' or 'cpu'")
        return
    if device == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise GridFileError("'train.device' = 'mps': not available on this machine; use 'auto' or 'cpu'")
        return
    raise GridFileError(f"'train.device' = {device!r}: expected 'auto', 'cpu', 'cuda', 'cuda:N' or 'mps'")


def check_run_config(cfg: Mapping[str, Any]) -> None:
    """Cross-key checks of one resolved run config (see the module docstring)."""
    from .augment import n_distinct_masks, ring_counts, ring_sizes
    from .windows import seconds_to_samples

    for dotted, value in _walk_numbers({k: v for k, v in cfg.items() if isinstance(v, Mapping)}, ""):
        if not math.isfinite(value):
            raise GridFileError(f"'{dotted}' = {value!r}: expected a finite number")
    for (section, key), limit in COUNT_LIMITS.items():
        value = cfg.get(section, {}).get(key)
        if isinstance(value, int | float) and value > limit:
            raise GridFileError(f"'{section}.{key}' = {value!r}: expected at most {limit:,}")

    aug, evaluate = cfg.get("augment", {}), cfg.get("evaluate", {})
    if {"n_train_masks", "n_test_masks", "mask_grids"} <= set(aug) and "rates" in evaluate:
        from .augment import TEST_RATES

        needed = aug["n_train_masks"] + aug["n_test_masks"]
        for rate in sorted(set(TEST_RATES) | set(evaluate["rates"])):
            if ring_counts(rate) == (0,) * len(ring_sizes()):
                continue  # only the empty mask: repeated by design
            per_grid = n_distinct_masks(rate)
            available = per_grid if aug["mask_grids"] == "shared" else per_grid**2
            if needed > available:
                raise GridFileError(
                    f"'augment.n_test_masks' = {aug['n_test_masks']} (+ n_train_masks = "
                    f"{aug['n_train_masks']}): only {available} distinct masks exist at rate {rate:g}"
                )

    data, windows, pre = cfg.get("data", {}), cfg.get("windows", {}), cfg.get("preprocess", {})
    if "window_s" in windows and "duration_s" in data and windows["window_s"] > data["duration_s"]:
        raise GridFileError(
            f"'windows.window_s' = {windows['window_s']} is longer than 'data.duration_s' = "
            f"{data['duration_s']}: no window fits in a segment"
        )
    fs = _data_fs(cfg)
    if fs is not None:
        for key in ("window_s", "step_s"):
            if key in windows and seconds_to_samples(windows[key], fs) < 1:
                raise GridFileError(
                    f"'windows.{key}' = {windows[key]} is 0 samples at {fs:g} Hz; expected at least "
                    f"{1 / fs:.2g} s"
                )
        if "high_hz" in pre and pre["high_hz"] >= fs / 2:
            raise GridFileError(
                f"'preprocess.high_hz' = {pre['high_hz']} is at or above Nyquist ({fs / 2:g} Hz for "
                f"fs = {fs:g} Hz); expected below {fs / 2:g}"
            )
    if data.get("source") == "synthetic":
        from .data.synthetic import simulate_recording

        # Unknown or invalid simulator keys are refused by config's own check of
        # data.synthetic (against the simulator); here only the cross-field rule.
        options = data.get("synthetic") or {}
        movement = float(options.get("movement_s", inspect.signature(simulate_recording).parameters["movement_s"].default))
        if "duration_s" in data and data["duration_s"] > movement:
            raise GridFileError(
                f"'data.duration_s' = {data['duration_s']} is longer than a movement "
                f"('data.synthetic.movement_s' = {movement:g})"
            )
    _check_device(cfg.get("train", {}).get("device"))
    model = cfg.get("model")
    options = cfg.get("model_options", {})
    if isinstance(model, str) and isinstance(options.get(model), Mapping):
        from .models import MODELS

        if model in MODELS:
            _check_options(options[model], _keyword_names(MODELS[model].__init__), f"model_options.{model}",
                           MODELS[model].__name__)


def check_grid(raw: Mapping[str, Any], grid: Any) -> None:
    """All checks of a loaded grid (``raw``: the file's mapping; ``grid``: the expanded Grid)."""
    check_name(raw.get("name"))
    check_tracking_uri(raw.get("tracking_uri"))
    if isinstance(raw.get("grid"), Mapping):
        check_axes_unique(raw["grid"])
    first_per_model = {key.model: key for key in reversed(grid.runs)}
    for key in first_per_model.values():
        check_run_config(grid.run_config(key))
