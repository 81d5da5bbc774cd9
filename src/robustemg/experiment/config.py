"""Parameter files: the schema, its validation and the expansion of a grid into runs.

A grid file is YAML with a ``grid`` section (the axes ``model``, ``augmentation``
and ``subject``, each a list) and setting sections that every run shares::

    name: demo
    grid:
      model: [cnn3d, capsnet3d]
      augmentation: ["0", "0.1", "0.25", "0.5", "0.75", combined]
      subject: [1]
    data: {source: synthetic, synthetic: {n_gestures: 12, fs: 1024}}
    train: {epochs: 8, batch_size: 16}
    stats: {unit: mask}

The ``stats`` section configures the summary's significance tables only; it is not
part of any run's config, so changing it never invalidates finished runs.

Everything is checked before anything runs: an unknown key, a wrong type or an
impossible value raises :class:`ConfigError` naming the file, the key and what
was expected (with the valid keys listed for unknown ones).
"""

from __future__ import annotations

import copy
import hashlib
import json
import numbers
import os
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ..augmentation.masks import AUGMENTATIONS, MASK_GRIDS
from ..core.names import MODEL_NAMES, NETWORK_NAMES
from ..core.paths import repo_root
from ..core.validation import ValidationError, check_int
from ..evaluation.stats import UNIT_MASK, UNIT_SUBJECT, UNITS
from ..faults.injection import FAULT_MODELS, FAULT_TYPES
from ..faults.mitigation import HANDLINGS
from ..sources import get_source, source_names
from .grid_checks import GridFileError, check_grid, check_run_config, load_grid_yaml

__all__ = [
    "ConfigError",
    "RunKey",
    "run_key",
    "Grid",
    "StatsSettings",
    "SCHEMA",
    "AUGMENTATIONS",
    "MODEL_NAMES",
    "NETWORK_NAMES",
    "default_config",
    "validate_config",
    "apply_overrides",
    "config_hash",
    "load_grid",
    "load_run_config",
]



class ConfigError(ValueError):
    """A parameter file or override is invalid; the message names file, key and expectation."""


@dataclass(frozen=True)
class Field:
    """One setting: its accepted types, default, and an optional value check.

    ``check`` returns an error string for a bad value, or None.
    """

    types: tuple[type, ...]
    default: Any
    doc: str
    check: Callable[[Any], str | None] | None = None
    nullable: bool = False


def _positive(v: Any) -> str | None:
    return None if v > 0 else "a value > 0"


def _non_negative(v: Any) -> str | None:
    return None if v >= 0 else "a value >= 0"


def _one_of(*choices: Any) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if v in choices else f"one of {list(choices)}"

    return check


def _repetitions(v: Any) -> str | None:
    ok = isinstance(v, list) and v and all(isinstance(r, int) and 1 <= r <= 5 for r in v)
    return None if ok else "a non-empty list of repetition numbers in 1..5"


def _rates(v: Any) -> str | None:
    ok = (
        isinstance(v, list)
        and v
        and all(isinstance(r, int | float) and 0 <= r < 1 for r in v)
        and 0 in v
    )
    return None if ok else "a non-empty list of dropout rates in [0, 1) that includes 0"


def _offsets(v: Any) -> str | None:
    return None if v in ("all", "center") else "'all' (the 9 shift patches) or 'center'"


def _patch(v: Any) -> str | None:
    ok = isinstance(v, list) and len(v) == 2 and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in v)
    return None if ok else "[rows, cols]: two positive integers (null: the grid's default patch)"


def _shifts(v: Any) -> str | None:
    ok = isinstance(v, list) and v and all(
        isinstance(o, list) and len(o) == 2 and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in o)
        for o in v
    )
    return None if ok else "a non-empty list of [row, col] offsets (null: the centred patch +/-1 electrode per axis)"


def _source_name(v: Any) -> str | None:
    """``data.source``: a registered source (:mod:`robustemg.sources`)."""
    return None if v in source_names() else f"one of {list(source_names())}"


def _source_fields() -> dict[str, Field]:
    """``data.<options_key>`` of every registered source that has its own settings."""
    return {
        source.options_key: Field(
            (dict,), {}, f"settings of data source {source.name!r} ({source.description})",
            source.check_options,
        )
        for source in map(get_source, source_names())
        if source.options_key
    }


_NUM = (int, float)


def _names(valid: Collection[str], what: str) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        ok = isinstance(v, list) and v and all(isinstance(x, str) and x in valid for x in v)
        return None if ok else f"a non-empty list of {what} from {list(valid)}"

    return check


def _fault_rates(v: Any) -> str | None:
    ok = isinstance(v, list) and v and all(isinstance(r, int | float) and 0 <= r < 1 for r in v)
    return None if ok else "a non-empty list of rates in [0, 1) (each needs test masks: see evaluate.rates)"


_FAULT_TYPES = FAULT_TYPES
_HANDLINGS = HANDLINGS

#: The schema: section -> key -> Field. ``data.synthetic`` and ``model_options.*``
#: are free-form keyword dicts, checked against the functions they feed.
SCHEMA: dict[str, dict[str, Field]] = {
    "data": {
        "source": Field(
            (str,), "synthetic", "a data source of robustemg.sources: " + ", ".join(map(repr, source_names())),
            _source_name,
        ),
        "folder": Field(
            (str,),
            None,
            "database folder with s1.mat..s20.mat (default: $ROBUSTEMG_DATA); for synthetic "
            "data, where generated files are cached (default: $ROBUSTEMG_SYNTHETIC_CACHE, else data/synthetic)",
            nullable=True,
        ),
        "duration_s": Field(_NUM, 1.2, "transient window per repetition, seconds", _positive),
        "context_s": Field(
            _NUM, 0.25, "context read on each side for zero-phase filtering, seconds", _non_negative
        ),
        "labels": Field((str,), "adjusted", "'adjusted' or 'cue' label vectors", _one_of("adjusted", "cue")),
        # data.synthetic (keyword arguments of simulate_recording, e.g. recording:
        # monopolar, grid: [16, 4]) and any other source's own settings: _source_fields.
        **_source_fields(),
    },
    "preprocess": {
        "low_hz": Field(_NUM, 10.0, "band-pass low edge, Hz", _positive),
        "high_hz": Field(_NUM, 500.0, "band-pass high edge, Hz", _positive),
        "order": Field((int,), 4, "Butterworth order", _positive),
        "notch_hz": Field(
            _NUM, None, "mains notch (with its harmonics below fs/2), Hz; null: none", _positive,
            nullable=True,
        ),
        "notch_q": Field(_NUM, 30.0, "quality factor of each mains notch", _positive),
        "train_repetitions": Field((list,), [1, 3, 4], "training repetitions", _repetitions),
        "test_repetitions": Field((list,), [2, 5], "test repetitions", _repetitions),
    },
    "windows": {
        "window_s": Field(_NUM, 0.2, "window length, seconds", _positive),
        "step_s": Field(_NUM, 0.01, "window step, seconds", _positive),
    },
    "augment": {
        "n_train_masks": Field((int,), 6, "training masks per dropout rate", _positive),
        "n_test_masks": Field((int,), 30, "test masks per dropout rate", _positive),
        "mask_seed": Field((int,), 0, "seed of the mask banks (the same for every model)"),
        "mask_grids": Field(
            (str,), "shared", "'shared': one mask covers both grids; 'independent'",
            _one_of(*MASK_GRIDS),
        ),
        "train_offsets": Field((str,), "all", "shift patches used in training", _offsets),
        "patch": Field(
            (list,), None, "[rows, cols] of the patch the models see (null: each grid axis longer than 4 "
            "loses one electrode per side: 6x6 of 8x8, 14x4 of 16x4)", _patch, nullable=True,
        ),
        "shifts": Field(
            (list,), None, "the [row, col] offsets of the patch that 'all' means (null: the centred patch "
            "and +/-1 electrode along each axis with room: the paper's nine of 8x8)", _shifts, nullable=True,
        ),
        # Only runs of a fault augmentation carry it (Grid.run_config): adding it left every other
        # run's config, and hence its hash, as it was.
        "faults": Field(
            (dict,), None, "realistic contact faults of the 'faults' and 'faults+combined' augmentations: "
            "types, weights, probability, rates, held_out, ranges, pool, seed "
            "(robustemg.faults.augment; null: the defaults)", nullable=True,
        ),
    },
    "model_options": {
        "cnn3d": Field((dict,), {}, "keyword arguments of CNN3D"),
        "capsnet3d": Field((dict,), {}, "keyword arguments of CapsNet3D"),
        "lda": Field(
            (dict,), {}, "keyword arguments of LDADecoder (zc_threshold, ssc_threshold, shrinkage)"
        ),
        "scale_time_with_fs": Field(
            (bool,), True, "set time_scale = fs / 2048 unless model options give one"
        ),
    },
    "train": {
        "mode": Field(
            (str,), "sequence", "'sequence', 'windows' or 'span'",
            _one_of("sequence", "windows", "span"),
        ),
        "epochs": Field((int,), 30, "maximum epochs", _positive),
        "batch_size": Field(
            (int,), 32, "segments (sequence mode), windows or spans (span mode) per batch", _positive
        ),
        "span_windows": Field(
            (int,), None, "consecutive windows per batch item in span mode (1..windows per segment)",
            _positive, nullable=True,
        ),
        "max_batches_per_epoch": Field(
            (int,), None, "cap on batches per epoch (the combined space is 25x larger)",
            _positive, nullable=True,
        ),
        "lr": Field(_NUM, 1e-3, "Adam learning rate", _positive),
        "lr_decay": Field(
            _NUM, None, "multiplicative learning-rate decay per epoch", _positive, nullable=True
        ),
        "weight_decay": Field(_NUM, 0.0, "Adam weight decay", _non_negative),
        "validation_repetitions": Field(
            (list,), [], "training repetitions held out for early stopping (whole repetitions)"
        ),
        "patience": Field(
            (int,), None, "early-stopping patience in epochs (needs validation_repetitions)",
            _positive, nullable=True,
        ),
        "seed": Field((int,), 0, "seed of weights, batch order and online masks"),
        "device": Field((str,), "auto", "'auto', 'cpu', 'cuda' or 'cuda:N'"),
        "num_threads": Field((int,), None, "torch CPU threads (default: torch's)", _positive, nullable=True),
    },
    "faults": {
        "enabled": Field((bool,), False, "run the fault protocol after the dropout protocol"),
        "augmentations": Field(
            (list,), ["0", "combined"], "augmentations whose runs evaluate faults",
            _names(AUGMENTATIONS, "augmentations"),
        ),
        "models": Field((list,), list(MODEL_NAMES), "models whose runs evaluate faults",
                        _names(MODEL_NAMES, "models")),
        # The default is the built-in types; the check reads the live registry, so a type registered
        # with register_fault is valid in a grid file too.
        "types": Field((list,), list(_FAULT_TYPES), "fault types", _names(FAULT_MODELS, "fault types")),
        "rates": Field((list,), [0.1, 0.25, 0.5, 0.75], "rates whose test masks select faulty electrodes",
                       _fault_rates),
        "n_masks": Field((int,), None, "first N test masks per rate (default: all)", _positive, nullable=True),
        "offsets": Field((str,), "center", "shift patches scored", _offsets),
        "handlings": Field((list,), list(_HANDLINGS), "handlings", _names(_HANDLINGS, "handlings")),
        "seed": Field((int,), 0, "seed of the fault parameters"),
        "derivation": Field(
            (str,), "auto", "'auto' (database and differential synthetic files: differential), "
            "'monopolar' or 'differential'", _one_of("auto", "monopolar", "differential"),
        ),
        "detector": Field((dict,), {}, "QualityThresholds keyword arguments"),
        "ranges": Field((dict,), {}, "FaultRanges keyword arguments ([low, high] lists)"),
    },
    "evaluate": {
        "rates": Field((list,), [0.0, 0.1, 0.25, 0.5, 0.75], "test dropout rates", _rates),
        "offsets": Field((str,), "all", "shift patches used in testing", _offsets),
        "batch_size": Field((int,), 16, "segments per forward pass", _positive),
    },
}

_TOP_LEVEL = {
    "name": "experiment name (default: the file's stem)",
    "description": "free text",
    "notebook": "run notebook, relative to the repository (default notebooks/train_evaluate.ipynb)",
    "summary_notebook": "summary notebook (default notebooks/summary.ipynb)",
    "tracking_uri": "MLflow tracking URI (default: the project's SQLite store)",
    "grid": "axes: model, augmentation, subject (lists)",
    "per_model": "settings that differ by model, e.g. {cnn3d: {train: {mode: windows}}}",
    "stats": "significance tables of the summary (unit: 'subject' or 'mask')",
    **{section: f"settings section ({', '.join(fields)})" for section, fields in SCHEMA.items()},
}
_GRID_AXES = ("model", "augmentation", "subject")
#: Axes a grid may add: ``session``, the training session of a source recorded in sessions
#: (absent: the run has no session, its name, key, config and hash are as before).
_OPTIONAL_AXES = ("session",)


def default_config() -> dict[str, dict[str, Any]]:
    """The defaults of every section, as a fresh nested dict."""
    return {s: {k: copy.deepcopy(f.default) for k, f in fields.items()} for s, fields in SCHEMA.items()}


def _where(source: str | os.PathLike | None) -> str:
    return f"{source}: " if source else ""


def validate_config(cfg: Mapping[str, Any], *, source: str | os.PathLike | None = None) -> None:
    """Check a resolved run config against :data:`SCHEMA` and cross-field rules.

    Raises
    ------
    ConfigError
        Naming the source file, the dotted key and what was expected.
    """
    where = _where(source)
    for section, fields in SCHEMA.items():
        values = cfg.get(section, {})
        for key, value in values.items():
            if key not in fields:
                raise ConfigError(
                    f"{where}unknown key '{section}.{key}'; valid keys: {', '.join(fields)}"
                )
            field = fields[key]
            if value is None and field.nullable:
                continue
            # bool is an int subclass: refuse True where a number is meant.
            if isinstance(value, bool) and bool not in field.types:
                raise ConfigError(f"{where}'{section}.{key}' = {value!r}: expected {field.doc}")
            if not isinstance(value, field.types):
                names = " or ".join(t.__name__ for t in field.types)
                raise ConfigError(
                    f"{where}'{section}.{key}' = {value!r}: expected {names} ({field.doc})"
                )
            if field.check is not None and (problem := field.check(value)) is not None:
                raise ConfigError(f"{where}'{section}.{key}' = {value!r}: expected {problem}")
    _check_cross_fields(cfg, where)


def _check_cross_fields(cfg: Mapping[str, Any], where: str) -> None:
    pre, train = cfg["preprocess"], cfg["train"]
    if pre["low_hz"] >= pre["high_hz"]:
        raise ConfigError(
            f"{where}'preprocess.low_hz' = {pre['low_hz']} must be below 'preprocess.high_hz' = {pre['high_hz']}"
        )
    overlap = set(pre["train_repetitions"]) & set(pre["test_repetitions"])
    if overlap:
        raise ConfigError(
            f"{where}repetitions {sorted(overlap)} are in both 'preprocess.train_repetitions' "
            "and 'preprocess.test_repetitions'"
        )
    val = train["validation_repetitions"]
    if not set(val) <= set(pre["train_repetitions"]):
        raise ConfigError(
            f"{where}'train.validation_repetitions' = {val}: expected a subset of the training "
            f"repetitions {pre['train_repetitions']} (test data never validates)"
        )
    if val and set(val) == set(pre["train_repetitions"]):
        raise ConfigError(f"{where}'train.validation_repetitions' = {val} leaves no training data")
    if train["patience"] is not None and not val:
        raise ConfigError(f"{where}'train.patience' needs 'train.validation_repetitions'")
    if train["mode"] == "span" and train["span_windows"] is None:
        raise ConfigError(f"{where}'train.mode' is 'span' but 'train.span_windows' is not set")
    _check_faults(cfg.get("faults"), cfg, where)
    if cfg["augment"].get("faults") is not None:
        from ..faults.augment import FaultAugmentSettings

        try:
            FaultAugmentSettings.from_config(cfg["augment"]["faults"])
        except ValidationError as err:
            raise ConfigError(f"{where}{err}") from None
    problem = get_source(cfg["data"]["source"]).check_settings(cfg["data"])
    if problem:
        raise ConfigError(f"{where}{problem}")
    if "model" in cfg and cfg["model"] not in MODEL_NAMES:
        raise ConfigError(f"{where}model {cfg['model']!r}: expected one of {list(MODEL_NAMES)}")
    if "augmentation" in cfg and cfg["augmentation"] not in AUGMENTATIONS:
        raise ConfigError(
            f"{where}augmentation {cfg['augmentation']!r}: expected one of {list(AUGMENTATIONS)}"
        )


def _check_faults(faults: Mapping[str, Any] | None, cfg: Mapping[str, Any], where: str) -> None:
    """The fault section's cross checks: rates with test masks, detector and range keywords."""
    if not faults:
        return
    from ..faults.injection import FaultRanges
    from ..faults.quality import QualityThresholds

    missing = sorted(set(map(float, faults["rates"])) - set(map(float, cfg["evaluate"]["rates"]))
                     - {0.1, 0.25, 0.5, 0.75})
    if missing:
        raise ConfigError(
            f"{where}'faults.rates' = {faults['rates']}: rates {missing} have no test masks; expected "
            f"rates of the protocol (0.1, 0.25, 0.5, 0.75) or of 'evaluate.rates'"
        )
    for key, cls in (("detector", QualityThresholds), ("ranges", FaultRanges)):
        try:
            cls.from_dict(faults[key], name=f"'faults.{key}'")
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{where}{err}") from None


def _merge(base: dict, update: Mapping, where: str, path: str = "") -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        dotted = f"{path}{key}"
        if key not in out:
            valid = ", ".join(out) if out else "(none)"
            raise ConfigError(f"{where}unknown key '{dotted}'; valid keys: {valid}")
        # Recurse into sections only: inside a section a dict value (data.synthetic,
        # model_options.cnn3d) is a free-form keyword dict and replaces the default.
        if path == "" and isinstance(value, Mapping) and isinstance(out[key], dict):
            out[key] = _merge(out[key], value, where, f"{dotted}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def _normalise(cfg: dict) -> dict:
    """Canonical numeric types, so equal settings hash equally (1 and 1.0)."""
    for section, fields in SCHEMA.items():
        for key, field in fields.items():
            if key not in cfg[section]:  # augment.faults: only in the runs of a fault augmentation
                continue
            v = cfg[section][key]
            if field.types == _NUM and isinstance(v, int) and not isinstance(v, bool):
                cfg[section][key] = float(v)
    cfg["evaluate"]["rates"] = sorted(float(r) for r in cfg["evaluate"]["rates"])
    return cfg


def apply_overrides(
    cfg: Mapping[str, Any], overrides: Mapping[str, Any] | None, *, source: str | None = None
) -> dict:
    """Apply ``{"train.epochs": 2, ...}`` style overrides and revalidate.

    Values given as strings (from the command line) are parsed as YAML scalars.
    """
    out = copy.deepcopy(dict(cfg))
    for dotted, value in (overrides or {}).items():
        if isinstance(value, str):
            value = yaml.safe_load(value)
        parts = dotted.split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            if not isinstance(node, dict) or part not in node:
                valid = ", ".join(node) if isinstance(node, dict) else "(none)"
                raise ConfigError(
                    f"{_where(source)}override '{dotted}': unknown key '{'.'.join(parts[: i + 1])}'; "
                    f"valid keys: {valid}"
                )
            node = node[part]
        leaf = parts[-1]
        free_form = len(parts) >= 3  # data.synthetic.X or model_options.cnn3d.X
        if not isinstance(node, dict) or (leaf not in node and not free_form):
            valid = ", ".join(node) if isinstance(node, dict) else "(none)"
            raise ConfigError(
                f"{_where(source)}override '{dotted}': unknown key; valid keys here: {valid}"
            )
        node[leaf] = value
    _normalise(out)
    validate_config(out, source=source)
    return out


def config_hash(cfg: Mapping[str, Any]) -> str:
    """A stable 16-hex-digit hash of a resolved run config (key order does not matter)."""
    blob = json.dumps(cfg, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True, order=True)
class RunKey:
    """One cell of the grid: (model, augmentation, subject[, training session]).

    ``session`` is the training session of a source recorded in sessions
    (``grid.session``, e.g. FlexEMG); None for a source without sessions, whose
    runs' names, configs and hashes do not mention it.
    """

    model: str
    augmentation: str
    subject: int
    session: int | None = None

    @property
    def name(self) -> str:
        """A readable run name, e.g. ``capsnet3d-aug0.5-s1``, ``cnn3d-aug0-s1-train3``."""
        base = f"{self.model}-aug{self.augmentation}-s{self.subject}"
        return base if self.session is None else f"{base}-train{self.session}"

    @property
    def ident(self) -> tuple[str, str, str, str]:
        """``(model, augmentation, subject, session)`` as the runs' tags spell them ("" for no session)."""
        return (self.model, self.augmentation, str(self.subject),
                "" if self.session is None else str(self.session))

    @property
    def tags(self) -> dict[str, str]:
        """The key's MLflow tags: model, augmentation, subject, and session where there is one."""
        out = {"model": self.model, "augmentation": self.augmentation, "subject": str(self.subject)}
        if self.session is not None:
            out["session"] = str(self.session)
        return out


def run_key(cfg: Mapping[str, Any]) -> RunKey:
    """The :class:`RunKey` of a resolved run config (``session`` only where the config has one)."""
    session = cfg.get("session")
    return RunKey(str(cfg["model"]), str(cfg["augmentation"]), int(cfg["subject"]),
                  None if session is None else int(session))


@dataclass(frozen=True)
class StatsSettings:
    """How the summary tests the accuracy drop (the grid file's ``stats`` section).

    Attributes
    ----------
    unit : str
        ``"subject"``: one value per subject (the mean over its test masks), the
        paper's unit; ``"mask"``: one value per test mask averaged over subjects.
    unit_from_file : bool
        True when the grid file sets ``stats.unit``; False when it is the default
        (``"subject"`` for 2 or more subjects, ``"mask"`` for one).
    """

    unit: str
    unit_from_file: bool


#: Keys of the ``stats`` section.
_STATS_KEYS = {"unit": f"statistical unit, one of {list(UNITS)}"}


def _stats_settings(raw: Any, subjects: list, path: Path) -> StatsSettings:
    """The validated ``stats`` section; ``subjects`` is the file's subject axis."""
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: 'stats' must be a mapping such as {{unit: subject}}")
    unknown = sorted(set(raw) - set(_STATS_KEYS))
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {['stats.' + k for k in unknown]}; valid keys: {', '.join(_STATS_KEYS)}")
    unit = raw.get("unit")
    if unit is None:
        return StatsSettings(UNIT_SUBJECT if len(subjects) >= 2 else UNIT_MASK, unit_from_file=False)
    if unit not in UNITS:
        raise ConfigError(f"{path}: 'stats.unit' = {unit!r}: expected one of {list(UNITS)}")
    if unit == UNIT_SUBJECT and len(subjects) < 2:
        raise ConfigError(
            f"{path}: 'stats.unit' = 'subject' needs at least 2 subjects per side, but "
            f"'grid.subject' has {len(subjects)} ({subjects}); use 'stats.unit: mask' for a "
            "single-subject grid"
        )
    return StatsSettings(unit, unit_from_file=True)


@dataclass(frozen=True)
class Grid:
    """A validated grid file.

    Attributes
    ----------
    name : str
        Experiment name.
    path : Path
        Absolute path of the grid file.
    runs : list of RunKey
        The expanded grid (after ``only`` filters), model-major order.
    settings : dict
        The shared settings sections, defaults filled in.
    stats : StatsSettings
        How the summary tests significance (not part of any run's config).
    """

    name: str
    path: Path
    description: str
    notebook: Path
    summary_notebook: Path
    tracking_uri: str | None
    axes: dict[str, list]
    runs: list[RunKey]
    settings: dict[str, dict[str, Any]]
    per_model: dict[str, dict[str, dict[str, Any]]]
    stats: StatsSettings = StatsSettings(UNIT_MASK, unit_from_file=False)

    def run_config(self, key: RunKey) -> dict[str, Any]:
        """The fully resolved, JSON-able config of one run (``per_model`` settings applied)."""
        # The sections, then the run's own keys (model, augmentation, subject, ...) beside them.
        cfg: dict[str, Any] = copy.deepcopy(self.per_model.get(key.model, self.settings))
        cfg.update(model=key.model, augmentation=key.augmentation, subject=key.subject)
        _fault_settings_for(cfg)
        if key.session is not None:  # absent otherwise: configs and hashes of session-less grids unchanged
            cfg["session"] = key.session
        cfg["grid"] = self.name
        return cfg

    def __len__(self) -> int:
        return len(self.runs)


def _fault_settings_for(cfg: dict) -> dict:
    """``augment.faults`` as the run uses it: resolved (defaults filled in) for a fault augmentation, else absent.

    A run that does not train on faults never reads the section, so it is left out of its
    config: its hash (and every finished run's) does not change when a grid file gains
    fault settings or the schema gains the key.
    """
    from ..core.names import FAULT_AUGMENTATIONS
    from ..faults.augment import resolve_fault_settings

    section = cfg["augment"].pop("faults", None)
    if cfg.get("augmentation") in FAULT_AUGMENTATIONS:
        cfg["augment"]["faults"] = resolve_fault_settings(section)
    return cfg


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"{path}: parameter file not found")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the parameter file ({err.strerror or err})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        utf16 = data[:2] in (b"\xff\xfe", b"\xfe\xff")
        raise ConfigError(
            f"{path}: not UTF-8 text (byte {err.start}: {'UTF-16 text' if utf16 else 'a binary file?'}); "
            "save the grid file as UTF-8 YAML"
        ) from None
    try:
        raw = load_grid_yaml(text) or {}
    except GridFileError as err:
        raise ConfigError(f"{path}: {err}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(err).split())})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level, got {type(raw).__name__}")
    return raw


def _axis(raw_grid: Mapping, axis: str, path: Path) -> list:
    values = raw_grid.get(axis)
    if values is None:
        raise ConfigError(f"{path}: 'grid.{axis}' is missing; the grid needs {', '.join(_GRID_AXES)}")
    if not isinstance(values, list) or not values:
        values = [values] if isinstance(values, str | int | float) else values
    if not isinstance(values, list) or not values:
        raise ConfigError(f"{path}: 'grid.{axis}' = {values!r}: expected a non-empty list")
    if axis == "model":
        bad = [v for v in values if v not in MODEL_NAMES]
        if bad:
            raise ConfigError(f"{path}: 'grid.model' has {bad}; valid models: {list(MODEL_NAMES)}")
        return [str(v) for v in values]
    if axis == "augmentation":
        values = [_augmentation_name(v) for v in values]
        bad = [v for v in values if v not in AUGMENTATIONS]
        if bad:
            raise ConfigError(
                f"{path}: 'grid.augmentation' has {bad}; valid augmentations: {list(AUGMENTATIONS)}"
            )
        return values
    bad = [v for v in values if not isinstance(v, int) or isinstance(v, bool) or v < 1]
    if bad:
        what = "training session numbers" if axis == "session" else "subject numbers"
        raise ConfigError(f"{path}: 'grid.{axis}' has {bad}; expected {what} >= 1")
    return values


def _check_sessions(axes: dict[str, list], settings: dict[str, Any], path: Path) -> None:
    """``grid.session`` against the source's training sessions (per subject); refused on a source without sessions."""
    source = get_source(settings["data"]["source"])
    for subject in axes["subject"]:
        declared = tuple(source.train_sessions(settings["data"], subject))
        if "session" not in axes:
            if declared:
                raise ConfigError(
                    f"{path}: data source {source.name!r} is recorded in sessions: 'grid.session' must list "
                    f"the training sessions to run, from {list(declared)} (subject {subject})"
                )
            continue
        if not declared:
            raise ConfigError(
                f"{path}: 'grid.session' = {axes['session']}: data source {source.name!r} has no sessions; "
                "remove 'grid.session'"
            )
        bad = [s for s in axes["session"] if s not in declared]
        if bad:
            raise ConfigError(
                f"{path}: 'grid.session' has {bad}: subject {subject} of data source {source.name!r} has "
                f"training sessions {list(declared)}"
            )


def _augmentation_name(value: Any) -> str:
    """YAML may give 0.5 as a float or 0 as an int: name them like the specs ("0.5", "0")."""
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int | float):
        return "0" if value == 0 else f"{float(value):g}"
    return str(value)


def _resolve_repo_path(value: str | None, default: str) -> Path:
    p = Path(value or default)
    return p if p.is_absolute() else (repo_root() / p).resolve()


def _per_model_settings(
    raw: Any, settings: dict[str, dict[str, Any]], path: Path
) -> dict[str, dict[str, dict[str, Any]]]:
    """Each model's full settings: the shared ones with its ``per_model`` sections merged in.

    A model's own sections override the shared ones key by key, so the CPU demo can train
    one model in windows mode and the other in sequence mode from one grid file.
    """
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: 'per_model' must map model names to settings sections")
    out = {}
    for model, sections in raw.items():
        if model not in MODEL_NAMES:
            raise ConfigError(f"{path}: 'per_model.{model}': valid models: {list(MODEL_NAMES)}")
        if not isinstance(sections, dict):
            raise ConfigError(f"{path}: 'per_model.{model}' must be a mapping of settings sections")
        merged = _merge(settings, sections, f"{path}: per_model.{model}: ")
        _normalise(merged)
        validate_config({**merged, "model": model}, source=f"{path} (per_model.{model})")
        out[model] = merged
    return out


def load_grid(
    path: str | os.PathLike, *, only: Mapping[str, Sequence[Any]] | None = None
) -> Grid:
    """Read and validate a grid file and expand its runs.

    Parameters
    ----------
    path : path-like
        The YAML grid file.
    only : mapping, optional
        Restrict axes, e.g. ``{"model": ["cnn3d"], "subject": ["1"]}`` (values
        may be strings, as from ``--only subject=1``).

    Raises
    ------
    ConfigError
        For a missing file, bad YAML, unknown keys, wrong types or values.
    """
    try:
        path = Path(path).resolve()
    except (OSError, RuntimeError) as err:  # RuntimeError: a symlink loop (Python < 3.13)
        raise ConfigError(f"{path}: cannot resolve the parameter file's path ({err})") from None
    raw = _read_yaml(path)
    unknown = set(raw) - set(_TOP_LEVEL)
    if unknown:
        raise ConfigError(
            f"{path}: unknown top-level key(s) {sorted(unknown)}; valid keys: {', '.join(_TOP_LEVEL)}"
        )
    raw_grid = raw.get("grid")
    if not isinstance(raw_grid, dict):
        raise ConfigError(f"{path}: 'grid' section missing; it needs {', '.join(_GRID_AXES)} lists")
    extra_axes = set(raw_grid) - set(_GRID_AXES) - set(_OPTIONAL_AXES)
    if extra_axes:
        raise ConfigError(f"{path}: unknown grid axis {sorted(extra_axes)}; valid axes: "
                          f"{', '.join(_GRID_AXES + _OPTIONAL_AXES)}")
    axes = {axis: _axis(raw_grid, axis, path) for axis in _GRID_AXES}
    axes.update({axis: _axis(raw_grid, axis, path) for axis in _OPTIONAL_AXES if axis in raw_grid})
    # From the file's subjects, before --only: the summary reads the whole grid.
    stats = _stats_settings(raw.get("stats"), axes["subject"], path)

    if only:
        for axis, wanted in only.items():
            if axis not in axes:
                raise ConfigError(f"--only {axis}=...: unknown axis; valid axes: {', '.join(axes)}")
            as_str = {_augmentation_name(w) if axis == "augmentation" else str(w) for w in wanted}
            kept = [v for v in axes[axis] if str(v) in as_str]
            if not kept:
                raise ConfigError(
                    f"--only {axis}={','.join(map(str, wanted))}: matches none of {axes[axis]} in {path}"
                )
            axes[axis] = kept

    settings = default_config()
    for section in SCHEMA:
        if section in raw:
            if not isinstance(raw[section], dict):
                raise ConfigError(f"{path}: '{section}' must be a mapping of settings")
            settings = _merge(settings, {section: raw[section]}, _where(path))
    _normalise(settings)
    probe = {**settings, "model": axes["model"][0], "augmentation": axes["augmentation"][0]}
    validate_config(probe, source=path)
    per_model = _per_model_settings(raw.get("per_model"), settings, path)
    _check_sessions(axes, settings, path)

    runs = [
        RunKey(m, a, s, k) for m in axes["model"] for a in axes["augmentation"] for s in axes["subject"]
        for k in axes.get("session", [None])
    ]
    grid = Grid(
        name=str(raw.get("name") or path.stem),
        path=path,
        description=str(raw.get("description") or ""),
        notebook=_resolve_repo_path(raw.get("notebook"), "notebooks/train_evaluate.ipynb"),
        summary_notebook=_resolve_repo_path(raw.get("summary_notebook"), "notebooks/summary.ipynb"),
        tracking_uri=raw.get("tracking_uri"),
        axes=axes,
        runs=runs,
        settings=settings,
        per_model=per_model,
        stats=stats,
    )
    try:
        check_grid(raw, grid)
    except ValidationError as err:
        raise ConfigError(f"{path}: {err}") from err
    return grid


def _run_number(path: Any, name: str, value: Any, meaning: str) -> int:
    """A run parameter that must be a whole number >= 1 (``subject``, ``session``), as an int.

    papermill's ``-r`` gives strings and numpy gives its own ints: both are taken; a float
    (``-p subject 1.7``), a bool or a number below 1 is refused naming the parameter.
    """
    try:
        if isinstance(value, str) and value.strip().isdigit():
            value = int(value)
        elif isinstance(value, numbers.Integral) and not isinstance(value, bool):
            value = int(value)
        check_int(name, value, 1)
    except ValidationError as err:
        raise ConfigError(f"{path}: {err} ({meaning})") from None
    return value


def load_run_config(
    params_file: str | os.PathLike,
    *,
    model: str,
    augmentation: str,
    subject: int,
    session: int | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The resolved config of one run of a grid file, with overrides applied.

    This is what the run notebook calls with its papermill parameters; the
    run need not be one of the grid's cells (any model/augmentation/subject
    is accepted and validated like a grid's: ``subject`` must be a whole number >= 1
    (papermill's ``-p subject 1.7`` is refused, not run as subject 1), and the
    overridden config passes the grid's checks (ranges, pairs).

    Raises
    ------
    ConfigError
        Naming the parameter (``subject``, ``model``, ...) or the key.
    """
    grid = load_grid(params_file)
    subject = _run_number(grid.path, "subject", subject, "the subject number: s<N>.mat, or the synthetic seed")
    sessions = grid.axes.get("session")
    if session is None and sessions:
        if len(sessions) > 1:
            raise ConfigError(f"{grid.path}: 'grid.session' has {sessions}: name the run's training session")
        session = sessions[0]
    if session is not None and not sessions:
        raise ConfigError(f"{grid.path}: session={session} was asked for but the grid has no 'grid.session' "
                          f"(data source {grid.settings['data']['source']!r})")
    if session is not None:
        session = _run_number(grid.path, "session", session, "the training session")
    key = RunKey(model, _augmentation_name(augmentation), subject, session)
    cfg = grid.run_config(key)
    cfg = apply_overrides(cfg, overrides, source=str(grid.path))
    try:
        check_run_config(cfg)
    except ValidationError as err:
        raise ConfigError(f"{grid.path}: {err}") from None
    return cfg
