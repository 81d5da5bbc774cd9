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
from collections.abc import Callable, Mapping
from typing import Any

import yaml

from ..core.names import NETWORK_CLASSES, NETWORK_OPTIONS
from ..core.validation import ValidationError, check_int, check_option, check_range, check_unique

__all__ = ["GridFileError", "load_grid_yaml", "check_axes_unique", "check_name", "check_tracking_uri",
           "check_run_config", "check_grid", "check_pair", "check_yaml_shape"]

#: Upper bounds of counts beyond which a value is a typo, not a setting.
COUNT_LIMITS = {
    ("train", "epochs"): 100_000,
    # The paper uses 6 and 30; every test mask is a full evaluation pass per rate and offset.
    ("augment", "n_train_masks"): 1_000,
    ("augment", "n_test_masks"): 1_000,
}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._ -]*$")
#: Longest experiment name: it names folders (outputs/<name>/<key>-<id>/), and file systems
#: refuse a name over 255 bytes (Errno 36).
MAX_NAME_CHARS = 100
#: Seeds: every generator the project seeds (numpy, torch) takes 0..2**32 - 1.
MAX_SEED = 2**32 - 1
#: Allowed values of numeric keys: (section, key) -> a check of core.validation (key, value).
RANGES: dict[tuple[str, str], Callable[[str, Any], Any]] = {
    ("train", "seed"): lambda k, v: check_int(k, v, 0, MAX_SEED),
    ("augment", "mask_seed"): lambda k, v: check_int(k, v, 0, MAX_SEED),
    ("faults", "seed"): lambda k, v: check_int(k, v, 0, MAX_SEED),
    # A Butterworth band-pass of order N has 2N poles; past 20 the filter rings for seconds.
    ("preprocess", "order"): lambda k, v: check_int(k, v, 1, 20),
    # Below 0.1 Hz the high-pass settles over minutes, longer than any segment's context.
    ("preprocess", "low_hz"): lambda k, v: check_range(k, v, 0.1, unit=" Hz"),
    # Context is read on each side of every segment and held in memory for all of them.
    ("data", "context_s"): lambda k, v: check_range(k, v, 0.0, 10.0, unit=" s"),
    # More threads than any machine has cores aborts libgomp (and never helps).
    ("train", "num_threads"): lambda k, v: check_int(k, v, 1, 256),
    ("train", "lr"): lambda k, v: check_range(k, v, 0.0, 1.0, low_inclusive=False),
}
#: Repetition lists: each repetition once (a repeat would count its data twice).
_REPETITION_KEYS = (("preprocess", "train_repetitions"), ("preprocess", "test_repetitions"),
                    ("train", "validation_repetitions"))
#: Shared hyper-parameters of the networks (models.base): (low, high]; drop_prob is [0, 1).
_NETWORK_OPTION_RANGES = {"width": (0.0, 16.0), "time_scale": (0.0, 16.0)}
#: (model, augmentation) pairs that cannot run, and why.
IMPOSSIBLE_PAIRS = {
    ("lda", "online"): "the lda model fits a fixed augmented space (a rate or 'combined'); online "
    "masks have none",
}


class GridFileError(ValidationError):
    """Raised through :class:`robustemg.experiment.config.ConfigError` by the callers (kept cycle-free)."""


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


#: Bounds of a grid file's YAML structure: nodes with every alias expanded, and nesting depth.
#: A real grid file has a few hundred nodes and 5 levels; past these it is a mistake or an
#: attack (a "billion laughs" alias bomb, a list nested thousands deep).
MAX_YAML_NODES = 100_000
MAX_YAML_DEPTH = 64


def check_yaml_shape(text: str) -> None:
    """Refuse YAML whose aliases expand beyond :data:`MAX_YAML_NODES` nodes or that nests too deep.

    Walks the parser's events without building anything (the parser keeps its own
    stack, so a deep file costs no recursion): each collection's size is counted with
    every alias standing for the full size of its anchor, which is what loading would
    build. Nine levels of nine aliases (387 million nodes, gigabytes) are refused
    after reading a few hundred bytes.

    Raises
    ------
    GridFileError
        Naming the line and the bound.
    """
    sizes: dict[str, int] = {}
    stack: list[list] = []  # [anchor, nodes so far] per open collection
    total = 0  # nodes of the whole document as loading would build them
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        line = event.start_mark.line + 1 if event.start_mark is not None else 0
        if isinstance(event, yaml.CollectionStartEvent):
            stack.append([event.anchor, 1])
            total += 1
            if len(stack) > MAX_YAML_DEPTH:
                raise GridFileError(f"line {line}: nested more than {MAX_YAML_DEPTH} levels deep; a grid "
                                    "file is a few levels of sections and lists")
            continue
        if isinstance(event, yaml.CollectionEndEvent):
            anchor, size = stack.pop()
            if anchor is not None:
                sizes[anchor] = size
            if stack:
                stack[-1][1] += size
            continue
        if isinstance(event, yaml.ScalarEvent):
            size = 1
            if event.anchor is not None:
                sizes[event.anchor] = 1
        elif isinstance(event, yaml.AliasEvent):
            size = sizes.get(event.anchor, 1)  # an unknown anchor is the composer's error
        else:
            continue
        if stack:
            stack[-1][1] += size
        total += size
        if total > MAX_YAML_NODES:
            raise GridFileError(
                f"line {line}: the file expands to more than {MAX_YAML_NODES:,} values with its aliases "
                "(*name) expanded; a grid file needs a few hundred (write the settings out, or nest "
                "fewer aliases)"
            )


def load_grid_yaml(text: str) -> Any:
    """``yaml.safe_load`` that raises :class:`GridFileError` on a duplicate key or a bad shape.

    The shape (:func:`check_yaml_shape`: alias expansion and depth) is checked before
    anything is built.
    """
    check_yaml_shape(text)
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:  # the composer recurses per level; the depth bound keeps clear of it
        raise GridFileError(f"nested too deep to read (more than {MAX_YAML_DEPTH} levels)") from None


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
    if len(name) > MAX_NAME_CHARS:
        raise GridFileError(f"'name' is {len(name)} characters: expected at most {MAX_NAME_CHARS} (it "
                            "names the experiment and the outputs/<name>/ folder)")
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


def _check_options(options: Any, accepted: set[str], key: str, what: str) -> None:
    if not isinstance(options, Mapping):
        return
    unknown = sorted(set(options) - accepted)
    if unknown:
        raise GridFileError(f"'{key}' has unknown option(s) {unknown}; {what} takes {sorted(accepted)}")


def _data_geometry(cfg: Mapping[str, Any]) -> Any:
    """The array a run will see (its source's declared geometry), or None if unknown."""
    from ..sources import get_source, source_names

    data = cfg.get("data", {})
    if data.get("source") not in source_names():
        return None
    try:
        return get_source(data["source"]).geometry(data)
    except (TypeError, ValueError):
        return None  # bad source settings: config's own check of them names the key


def _data_fs(cfg: Mapping[str, Any]) -> float | None:
    """The sampling rate a run will see: its source's geometry's."""
    geometry = _data_geometry(cfg)
    return None if geometry is None else geometry.fs


def _check_patch(cfg: Mapping[str, Any]) -> tuple[int, int]:
    """The run's patch (``augment.patch`` against the source's grid) and its shifts, checked.

    Returns the paper's 6x6 where the geometry is unknown (bad source settings,
    which config's own checks name).
    """
    from ..augmentation.masks import PATCH_SIZE, resolve_offsets, resolve_patch

    aug = cfg.get("augment", {})
    geometry = _data_geometry(cfg)
    if geometry is None:
        return (PATCH_SIZE, PATCH_SIZE)
    try:
        patch = resolve_patch(aug.get("patch"), geometry.shape)
    except ValueError as err:
        raise GridFileError(f"{err} of data source {cfg['data']['source']!r} ({geometry.describe()})") from None
    if aug.get("shifts") is not None:
        try:
            resolve_offsets([tuple(o) for o in aug["shifts"]], geometry.shape, patch)
        except ValueError as err:
            raise GridFileError(f"'augment.shifts' = {aug['shifts']}: {err}") from None
    return patch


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
    from ..augmentation.masks import n_distinct_masks, ring_counts, ring_sizes
    from ..data.windows import seconds_to_samples

    for dotted, value in _walk_numbers({k: v for k, v in cfg.items() if isinstance(v, Mapping)}, ""):
        if not math.isfinite(value):
            raise GridFileError(f"'{dotted}' = {value!r}: expected a finite number")
    for (section, key), limit in COUNT_LIMITS.items():
        value = cfg.get(section, {}).get(key)
        if isinstance(value, int | float) and value > limit:
            raise GridFileError(f"'{section}.{key}' = {value!r}: expected at most {limit:,}")

    aug, evaluate = cfg.get("augment", {}), cfg.get("evaluate", {})
    patch = _check_patch(cfg)
    if {"n_train_masks", "n_test_masks", "mask_grids"} <= set(aug) and "rates" in evaluate:
        from ..augmentation.masks import TEST_RATES

        needed = aug["n_train_masks"] + aug["n_test_masks"]
        for rate in sorted(set(TEST_RATES) | set(evaluate["rates"])):
            if ring_counts(rate, patch) == (0,) * len(ring_sizes(patch)):
                continue  # only the empty mask: repeated by design
            per_grid = n_distinct_masks(rate, patch)
            available = per_grid if aug["mask_grids"] == "shared" else per_grid**2
            if needed > available:
                raise GridFileError(
                    f"'augment.n_test_masks' = {aug['n_test_masks']} (+ n_train_masks = "
                    f"{aug['n_train_masks']}): only {available} distinct masks exist at rate {rate:g}"
                    f" on a {patch[0]}x{patch[1]} patch"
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
    from ..sources import get_source, source_names

    if data.get("source") in source_names():
        problem = get_source(data["source"]).check_run(data)
        if problem:
            raise GridFileError(problem)
    _check_device(cfg.get("train", {}).get("device"))
    _check_ranges(cfg)
    model = cfg.get("model")
    options = cfg.get("model_options", {})
    if isinstance(model, str) and isinstance(options.get(model), Mapping):
        if model in NETWORK_OPTIONS:
            _check_options(options[model], set(NETWORK_OPTIONS[model]), f"model_options.{model}",
                           NETWORK_CLASSES[model])
            _check_model_option_values(model, options[model])
    check_pair(model, cfg.get("augmentation"))


def check_pair(model: Any, augmentation: Any, keys: str = "") -> None:
    """Refuse a (model, augmentation) pair of :data:`IMPOSSIBLE_PAIRS` (``keys``: the runs it makes)."""
    why = IMPOSSIBLE_PAIRS.get((model, augmentation))
    if why is not None:
        raise GridFileError(
            f"model {model!r} with augmentation {augmentation!r}{keys} cannot run: {why}; drop one of "
            "them from the grid, or leave the pair out with --only (e.g. --only model=cnn3d,capsnet3d)"
        )


def _check_ranges(cfg: Mapping[str, Any]) -> None:
    """The :data:`RANGES` of numeric keys, unique repetitions, integer simulator settings."""
    for (section, key), check in RANGES.items():
        value = cfg.get(section, {}).get(key)
        if value is not None:  # None: absent, or a nullable key left at its default
            check(f"{section}.{key}", value)
    for section, key in _REPETITION_KEYS:
        check_unique(f"{section}.{key}", cfg.get(section, {}).get(key))
    data = cfg.get("data", {})
    if data.get("source") == "synthetic" and isinstance(data.get("synthetic"), Mapping):
        from ..simulation.synthetic import simulate_recording

        defaults = {name: p.default for name, p in inspect.signature(simulate_recording).parameters.items()}
        for name, value in data["synthetic"].items():
            # The simulator counts with these (gestures, repetitions, motor units): 4.5 is no count.
            if isinstance(defaults.get(name), int) and not isinstance(defaults[name], bool):
                check_int(f"data.synthetic.{name}", value)


def _check_model_option_values(model: str, options: Mapping[str, Any]) -> None:
    """Values of ``model_options.<model>`` with the checks the model's constructor applies itself."""
    for name, value in options.items():
        dotted = f"model_options.{model}.{name}"
        if name in _NETWORK_OPTION_RANGES:
            low, high = _NETWORK_OPTION_RANGES[name]
            check_range(dotted, value, low, high, low_inclusive=False)
        elif name == "drop_prob":
            check_range(dotted, value, 0.0, 1.0, high_inclusive=False)
        elif name == "batch_norm":
            check_option(dotted, value, (True, False))
        elif name == "activation":
            from ..models import base  # torch: only for a grid file that names an activation

            try:
                base.check_activation(value)
            except ValueError as err:
                raise GridFileError(f"'{dotted}': {err}") from None
    if model == "lda":
        from ..models.lda.features import check_threshold
        from ..models.lda.model import check_shrinkage

        for name, check in (("zc_threshold", lambda v: check_threshold("zc_threshold", v)),
                            ("ssc_threshold", lambda v: check_threshold("ssc_threshold", v)),
                            ("shrinkage", check_shrinkage)):
            if name in options:
                try:
                    check(options[name])
                except (TypeError, ValueError) as err:
                    raise GridFileError(f"'model_options.lda.{name}' = {options[name]!r}: {err}") from None


def check_grid(raw: Mapping[str, Any], grid: Any) -> None:
    """All checks of a loaded grid (``raw``: the file's mapping; ``grid``: the expanded Grid)."""
    check_name(raw.get("name"))
    check_tracking_uri(raw.get("tracking_uri"))
    if isinstance(raw.get("grid"), Mapping):
        check_axes_unique(raw["grid"])
    for model, augmentation in IMPOSSIBLE_PAIRS:
        keys = [key.name for key in grid.runs if (key.model, key.augmentation) == (model, augmentation)]
        if keys:
            check_pair(model, augmentation, f" ({len(keys)} runs: {', '.join(keys[:3])}"
                       f"{', ...' if len(keys) > 3 else ''})")
    first_per_model = {key.model: key for key in reversed(grid.runs)}
    for key in first_per_model.values():
        check_run_config(grid.run_config(key))
