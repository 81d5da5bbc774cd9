"""One run of the grid: load, prepare, augment, train, test under dropout, log.

The run notebook calls these steps one by one (showing plots between them);
:func:`run_experiment` chains them for the command line and the tests. Every
step takes the resolved run config of :mod:`robustemg.experiment.config`.
"""

from __future__ import annotations

import inspect
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict, cast

import numpy as np
import pandas as pd
import torch

from .. import models
from ..augmentation import masks as augment
from ..core.names import LDA
from ..data import Segments
from ..data.windows import window_params
from ..evaluation.protocol import ProtocolResult, evaluate_dropout
from ..models.decoder import ClosedFormDecoder, Decoder
from ..preprocessing.prepare import PreparedSubject, load_prepared_subject
from ..sources import get_source
from ..sources.synthetic import synthetic_cache_folder
from ..training import datasets
from ..training.trainer import EpochMetrics, TrainConfig, Trainer

__all__ = [
    "LDA",
    "RunData",
    "RunResult",
    "subject_path",
    "synthetic_cache_folder",
    "run_geometry",
    "run_patch",
    "run_offsets",
    "load_run_data",
    "make_banks",
    "make_model",
    "build_loaders",
    "fault_pool",
    "train_model",
    "evaluate_model",
    "run_experiment",
    "log_run",
    "run_faults",
]


@dataclass
class RunData:
    """Everything a run derives from its data before training.

    Attributes
    ----------
    prepared : PreparedSubject
        Filtered, z-scored (train statistics), rectified train and test segments.
    path : Path
        The subject file that was read.
    window_samples, step_samples : int
    n_outputs : int
        Classes the model predicts (65 for the database).
    seconds : dict
        Wall time of loading and preparing (``load_prepare``), and of loading the
        raw segments (``load``) when they are kept.
    segments : Segments or None
        As loaded (with context), shape ``(n_segments, n_grids, n_samples, rows,
        cols)``; only with ``load_run_data(cfg, keep_segments=True)`` (raw traces,
        streaming replay), else None: a run holds only the prepared arrays.
    patch : (int, int)
        The patch the models see (:func:`run_patch`; the paper's 6x6).
    """

    prepared: PreparedSubject
    path: Path
    window_samples: int
    step_samples: int
    n_outputs: int
    seconds: dict[str, float] = field(default_factory=dict)
    segments: Segments | None = None
    patch: tuple[int, int] = (augment.PATCH_SIZE, augment.PATCH_SIZE)

    @property
    def geometry(self) -> Any:
        """The recording's :class:`robustemg.data.geometry.ArrayGeometry`."""
        return self.prepared.train.geometry

    @property
    def fs(self) -> float:
        """Sampling rate in Hz."""
        return self.prepared.train.fs

    @property
    def n_grids(self) -> int:
        return self.prepared.train.n_grids

    @property
    def skipped(self) -> tuple[str, ...]:
        """What the loader left out or padded (``Segments.skipped``)."""
        return self.prepared.train.skipped


@dataclass
class RunResult:
    """What one run produced."""

    config: dict[str, Any]
    history: pd.DataFrame
    protocol: ProtocolResult
    model: torch.nn.Module
    seconds: dict[str, float]
    faults: Any = None  # robustemg.faults.protocol.FaultResult when the grid file asks for faults

    @property
    def accuracy_by_rate(self) -> dict[float, float]:
        return self.protocol.accuracy_by_rate

    @property
    def per_mask(self) -> pd.DataFrame:
        return self.protocol.per_mask


def run_geometry(cfg: dict[str, Any]) -> Any:
    """The array the run's source declares (:class:`robustemg.data.geometry.ArrayGeometry`)."""
    return get_source(cfg["data"]["source"]).geometry(cfg["data"], cfg.get("subject"))


def run_patch(cfg: dict[str, Any]) -> tuple[int, int]:
    """The run's patch ``(rows, cols)``: ``augment.patch`` checked against the grid, else the grid's default.

    See :func:`robustemg.augmentation.masks.default_patch` (the paper's 6x6 of an 8x8 grid).
    """
    return augment.resolve_patch(cfg["augment"].get("patch"), run_geometry(cfg).shape)


def run_offsets(cfg: dict[str, Any], offsets: str) -> Any:
    """An offsets setting (``"all"`` or ``"center"``) as the protocols take it.

    ``"all"`` is ``augment.shifts`` where the grid file lists them, else it is
    passed on (the +/-1 shifts of :func:`robustemg.augmentation.masks.shift_offsets`).
    """
    shifts = cfg["augment"].get("shifts")
    if offsets == "all" and shifts is not None:
        return [(int(r), int(c)) for r, c in shifts]
    return offsets


def subject_path(cfg: dict[str, Any]) -> Path:
    """The file of the run's subject, from its source: e.g. ``<folder>/s<N>.mat``, simulated first for synthetic data.

    Raises
    ------
    FileExistsError
        The synthetic cache's ``s<N>.mat`` exists and the simulator did not write
        it (e.g. ``data.folder`` points at the real database): it is never overwritten.
    """
    return get_source(cfg["data"]["source"]).ensure_subject_file(cfg["data"], int(cfg["subject"]))


def load_run_data(cfg: dict[str, Any], *, keep_segments: bool = False) -> RunData:
    """Load the subject and prepare it (filter, z-score fitted on training repetitions, rectify).

    Parameters
    ----------
    cfg : dict
        A resolved run config.
    keep_segments : bool
        Also load the raw segments (with context) with
        :func:`robustemg.data.load_subject` into ``RunData.segments`` (raw traces,
        streaming replay). The prepared arrays always come from
        :func:`robustemg.preprocessing.prepare.load_prepared_subject` (a chunk of segments at
        a time), so a run that does not keep the segments never holds them: its
        peak memory is about the prepared arrays.

    Returns
    -------
    RunData
    """
    t0 = time.perf_counter()
    path = subject_path(cfg)
    data, pre = cfg["data"], cfg["preprocess"]
    source = get_source(data["source"])
    load = {
        "duration_s": data["duration_s"],
        "context_s": data["context_s"],
        "labels": data["labels"],
    }
    prepare = {
        # The source's splits: the database's are preprocess.*_repetitions; a dataset
        # recorded in sessions (flexemg) names its training and test trials itself.
        **dict(zip(("train_repetitions", "test_repetitions"),
                   source.splits(data, int(cfg["subject"]), pre), strict=True)),
        "low_hz": pre["low_hz"],
        "high_hz": pre["high_hz"],
        "order": pre["order"],
        "notch_hz": pre["notch_hz"],
        "notch_q": pre["notch_q"],
        # The LDA's zero crossings and slope-sign changes need the signed signal;
        # zeroing an electrode is the same dropout either way.
        "rectified": models.DECODERS[cfg["model"]].rectified_input if cfg.get("model") else True,
    }
    prepared = load_prepared_subject(path, **load, **prepare, opener=source.opener(data, cfg["subject"], train_session=cfg.get("session")))
    seconds = {"load_prepare": time.perf_counter() - t0}
    segments = None
    if keep_segments:
        t1 = time.perf_counter()
        segments = source.load_segments(path, data, cfg["subject"], train_session=cfg.get("session"))
        seconds["load"] = time.perf_counter() - t1
    fs = prepared.train.fs
    declared = run_geometry(cfg)
    held = prepared.train.geometry
    assert held is not None  # Segments.__post_init__ infers one when none is given
    if held.grid_shape != declared.grid_shape:
        raise ValueError(
            f"{path}: holds {held.describe()} but data source "
            f"{data['source']!r} declares {declared.describe()}"
        )
    window_samples, step_samples = window_params(
        fs, cfg["windows"]["window_s"], cfg["windows"]["step_s"]
    )
    # The database's models predict its 65 gestures; a synthetic subject's, the gestures it has.
    n_outputs = source.n_classes(data, np.concatenate([prepared.train.gesture, prepared.test.gesture]))
    return RunData(
        prepared=prepared,
        path=Path(path),
        window_samples=window_samples,
        step_samples=step_samples,
        n_outputs=n_outputs,
        seconds=seconds,
        segments=segments,
        patch=run_patch(cfg),
    )


def make_banks(cfg: dict[str, Any], n_grids: int) -> augment.MaskBanks:
    """Training and test mask banks for every rate of the protocol, from the logged seed."""
    aug = cfg["augment"]
    rates = sorted(set(augment.TEST_RATES) | set(cfg["evaluate"]["rates"]))
    return augment.make_mask_banks(
        rates,
        n_train=aug["n_train_masks"],
        n_test=aug["n_test_masks"],
        seed=aug["mask_seed"],
        mask_grids=aug["mask_grids"],
        n_grids=n_grids,
        size=run_patch(cfg),
    )


def make_model(cfg: dict[str, Any], run: RunData) -> Any:
    """The run's model (``cfg["model"]``), sized for its data; ``time_scale`` follows fs unless given.

    Unlike :func:`robustemg.models.build_model` (a model by name and keyword
    arguments), this reads the name and options from a run config and the
    geometry (grids, window, classes) from the run's data.
    """
    options = dict(cfg["model_options"][cfg["model"]])
    # The run's defaults for what a decoder takes (the LDA has no time scale and no seed).
    accepts = inspect.signature(models.DECODERS[cfg["model"]]).parameters
    if "time_scale" in accepts and cfg["model_options"]["scale_time_with_fs"] and "time_scale" not in options:
        options["time_scale"] = models.time_scale_for(run.fs)
    if "seed" in accepts:
        options.setdefault("seed", cfg["train"]["seed"])
    return models.build_model(
        cfg["model"],
        n_grids=run.n_grids,
        n_times=run.window_samples,
        n_outputs=run.n_outputs,
        patch=run.patch,
        **options,
    )


def _split_validation(cfg: dict[str, Any], train: Segments) -> tuple[Segments, Segments | None]:
    val_reps = cfg["train"]["validation_repetitions"]
    if not val_reps:
        return train, None
    fit_reps = [r for r in cfg["preprocess"]["train_repetitions"] if r not in val_reps]
    return train.select_repetitions(fit_reps), train.select_repetitions(val_reps)


class _DatasetGeometry(TypedDict):
    """The window and patch keywords every dataset of a run takes."""

    window_samples: int
    step_samples: int
    patch_size: tuple[int, int]


def build_loaders(
    cfg: dict[str, Any], run: RunData, banks: augment.MaskBanks
) -> tuple[datasets.BatchLoader, datasets.BatchLoader | None]:
    """Training loader over the augmented space and an optional clean validation loader.

    Validation uses whole training repetitions (never test data), clean, at the
    centre patch, so it measures fit, not robustness.
    """
    train_cfg = cfg["train"]
    fit, val = _split_validation(cfg, run.prepared.train)
    spec = augment.parse_augmentation(cfg["augmentation"])
    if spec.online:
        masks = None
        online = augment.OnlineMasks(
            rates=spec.online_rates, seed=train_cfg["seed"], mask_grids=cfg["augment"]["mask_grids"],
            size=run.patch,
        )
    else:
        masks = augment.training_masks(spec, banks)
        online = None
    pool = fault_pool(cfg, run, fit) if spec.faults else None
    offsets = run_offsets(cfg, cfg["augment"]["train_offsets"])
    geometry: _DatasetGeometry = {
        "window_samples": run.window_samples, "step_samples": run.step_samples, "patch_size": run.patch,
    }
    train_ds: datasets.SegmentDataset | datasets.SpanDataset | datasets.WindowDataset
    if train_cfg["mode"] == "sequence":
        train_ds = datasets.SegmentDataset(fit, masks=masks, offsets=offsets, online=online, faults=pool, **geometry)
    elif train_cfg["mode"] == "span":
        train_ds = datasets.SpanDataset(
            fit, masks=masks, offsets=offsets, online=online, faults=pool,
            span_windows=train_cfg["span_windows"], **geometry,
        )
    else:
        train_ds = datasets.WindowDataset(fit, masks=masks, offsets=offsets, online=online, faults=pool, **geometry)
    train_loader = datasets.BatchLoader(
        train_ds,
        train_cfg["batch_size"],
        shuffle=True,
        seed=train_cfg["seed"],
        max_batches=train_cfg["max_batches_per_epoch"],
    )
    val_loader = None
    if val is not None:
        val_ds = datasets.SegmentDataset(
            val, masks=None, offsets="center", window_samples=run.window_samples,
            step_samples=run.step_samples, patch_size=run.patch,
        )
        val_loader = datasets.BatchLoader(val_ds, cfg["evaluate"]["batch_size"], shuffle=False)
    return train_loader, val_loader


def fault_pool(cfg: dict[str, Any], run: RunData, fit: Segments) -> Any:
    """The pool of faulted, prepared copies of the training segments ``fit`` (``augment.faults``).

    The raw segments (with context) are loaded again from the run's file, the
    training repetitions (less the validation ones) selected in the order of
    ``fit``, faulted where the fault protocol faults them (the simulator's contacts
    where a differential subject has them, else through the derivation,
    ``faults.derivation``) and prepared with the run's band and z-score. The raw
    segments are dropped on return: the run keeps the pool, ``augment.faults.pool``
    prepared copies of ``fit``.

    Returns
    -------
    robustemg.augmentation.faults.FaultPool
    """
    from ..faults.augment import FaultAugmentSettings, build_fault_pool
    from ..faults.protocol import raw_test_contacts, recording_derivation

    settings = FaultAugmentSettings.from_config(cfg["augment"].get("faults"))
    data = cfg["data"]
    source = get_source(data["source"])
    segments = source.load_segments(run.path, data, cfg.get("subject"), train_session=cfg.get("session"))
    train_reps, _ = source.splits(data, int(cfg["subject"]), cfg["preprocess"])
    val_reps = cfg["train"]["validation_repetitions"]
    raw = segments.select_repetitions([r for r in train_reps if r not in val_reps])
    del segments
    if raw.n_segments != fit.n_segments or not np.array_equal(raw.gesture, fit.gesture):
        raise ValueError(
            f"{run.path}: {raw.n_segments} raw training segments do not match the {fit.n_segments} "
            "prepared ones (expected the same segments in the same order)"
        )
    derivation = recording_derivation(cfg)
    contacts = raw_test_contacts(cfg, run.path, raw) if derivation is not None else None
    return build_fault_pool(
        raw, fit.emg, settings, mean=run.prepared.mean, std=run.prepared.std,
        filter_kwargs=run.prepared.filter_kwargs,
        rectified=bool(models.DECODERS[cfg["model"]].rectified_input), mask_grids=cfg["augment"]["mask_grids"],
        derivation=derivation, contacts=contacts,
    )


def train_model(
    cfg: dict[str, Any],
    run: RunData,
    model: Decoder,
    banks: augment.MaskBanks,
    *,
    logger: Any | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    progress: bool = True,
) -> pd.DataFrame:
    """Train ``model`` in place; per-epoch metrics go to ``logger`` as they come."""
    if cfg["train"]["num_threads"]:
        torch.set_num_threads(cfg["train"]["num_threads"])
    if model.closed_form:
        return _fit_closed_form(cfg, run, model, banks, logger=logger, progress=progress)
    train_loader, val_loader = build_loaders(cfg, run, banks)

    def log_epoch(m: EpochMetrics) -> None:
        if logger is None:
            return
        metrics = {
            "train_loss": m.train_loss,
            "train_acc": m.train_acc,
            "lr": m.lr,
            "epoch_seconds": m.seconds,
        }
        if m.val_acc is not None:
            metrics["val_acc"] = m.val_acc
        logger.log_metrics(metrics, step=m.epoch)

    trainer = Trainer(
        model,
        TrainConfig.from_section(cfg["train"]),
        window_samples=run.window_samples,
        step_samples=run.step_samples,
        checkpoint_path=checkpoint_path,
        callbacks=[log_epoch],
        progress=progress,
    )
    return trainer.fit(train_loader, val_loader)


def _fit_closed_form(
    cfg: dict[str, Any],
    run: RunData,
    model: Decoder,
    banks: augment.MaskBanks,
    *,
    logger: Any | None,
    progress: bool,
) -> pd.DataFrame:
    """A closed-form decoder's ``fit`` on the networks' training space (same masks, offsets, repetitions)."""
    spec = augment.parse_augmentation(cfg["augmentation"])
    if spec.online:
        raise ValueError(
            f"augmentation {cfg['augmentation']!r}: the {cfg['model']} model fits a fixed augmented "
            "space (a rate or 'combined'); online masks have no fixed space"
        )
    fit, _ = _split_validation(cfg, run.prepared.train)
    if fit.context_samples != 0:
        raise ValueError(f"segments.context_samples={fit.context_samples}: fit on prepared segments")
    emg, gesture = fit.emg, fit.gesture
    if spec.faults:
        # A closed-form fit has no epochs to draw items in: it fits once on the clean segments
        # plus the pool entries one fixed draw keeps (each with the pool's probability), every
        # one of them under every copy's mask.
        pool = fault_pool(cfg, run, fit)
        kept = pool.fixed_selection()
        emg = np.concatenate([fit.emg, pool.emg[kept]])
        gesture = np.concatenate([fit.gesture, fit.gesture[kept % fit.n_segments]])
    model = cast(ClosedFormDecoder, model)  # closed_form: it has fit and history_
    model.fit(
        emg,
        gesture,
        masks=augment.training_masks(spec, banks),
        offsets=run_offsets(cfg, cfg["augment"]["train_offsets"]),
        window_samples=run.window_samples,
        step_samples=run.step_samples,
        progress=progress,
    )
    history: pd.DataFrame = model.history_
    if logger is not None:
        row = history.iloc[0]
        logger.log_metrics(
            {"train_loss": row["train_loss"], "train_acc": row["train_acc"], "epoch_seconds": row["seconds"]},
            step=int(row["epoch"]),
        )
    return history


def evaluate_model(
    cfg: dict[str, Any],
    run: RunData,
    model: Decoder,
    banks: augment.MaskBanks,
    *,
    progress: bool = True,
) -> ProtocolResult:
    """The dropout protocol on the run's test repetitions."""
    protocol = {
        "window_samples": run.window_samples,
        "step_samples": run.step_samples,
        "rates": cfg["evaluate"]["rates"],
        "offsets": run_offsets(cfg, cfg["evaluate"]["offsets"]),
        "progress": progress,
    }
    source = get_source(cfg["data"]["source"])
    groups = source.test_groups(cfg["data"], int(cfg["subject"]), run.prepared.test)

    def score(test: Segments) -> ProtocolResult:
        # Every decoder through its masked_scorer (the LDA: clean features once, then
        # one matrix product per mask and shift; it ignores batch_size).
        return evaluate_dropout(model, test, banks, batch_size=cfg["evaluate"]["batch_size"], **protocol)

    if groups is None:
        return score(run.prepared.test)
    result = GroupedProtocolResult.combine(
        {name: score(run.prepared.test.select(index)) for name, index in groups.items()},
        primary=source.primary_group(cfg["data"], int(cfg["subject"]), train_session=cfg.get("session")),
    )
    result.per_offset = clean_offset_table(cfg, run, model, banks, groups)
    return result


def clean_offset_table(
    cfg: dict[str, Any], run: RunData, model: Decoder, banks: augment.MaskBanks,
    groups: dict[int, np.ndarray],
) -> pd.DataFrame:
    """Clean (0 %) accuracy at each shift offset alone, per test group (session).

    The cross-session table's "tested at the centre patch", "mean over the shifts"
    (the protocol's way) and "best shift" (an array moved by a row) come from it.
    One clean pass per offset and session, next to the protocol's masks x offsets.

    Returns
    -------
    DataFrame
        Columns ``test_session, row, col, centre, accuracy, train_offsets``
        (``train_offsets``: the run's ``augment.train_offsets``, "all" or "center").
    """
    grid = run.prepared.test.emg.shape[-2:]
    offsets = augment.resolve_offsets(run_offsets(cfg, "all"), grid, run.patch)
    centre = tuple(augment.resolve_offsets("center", grid, run.patch)[0])
    rows = []
    for name, index in groups.items():
        test = run.prepared.test.select(index)
        for r, c in offsets:
            one = evaluate_dropout(model, test, banks, offsets=[(r, c)],
                                   batch_size=cfg["evaluate"]["batch_size"],
                                   window_samples=run.window_samples, step_samples=run.step_samples,
                                   rates=[0.0], progress=False)
            rows.append({"test_session": int(name), "row": int(r), "col": int(c),
                         "centre": (int(r), int(c)) == centre,
                         "accuracy": float(one.per_mask["accuracy"].iloc[0]),
                         "train_offsets": cfg["augment"]["train_offsets"]})
    return pd.DataFrame(rows)


def score_centre_trained_twin(
    cfg: dict[str, Any], run: RunData, banks: augment.MaskBanks, protocol: ProtocolResult,
    *, progress: bool = False,
) -> pd.DataFrame | None:
    """Train the run's model again at the centre patch only and add its clean per-offset scores.

    For the augmentations the source names (:meth:`robustemg.sources.Source.centre_twin_augmentations`,
    flexemg's ``data.flexemg.centre_trained_twin``) on a source with test sessions, when the run itself trains with shifts (``augment.train_offsets:
    all``): the same model, augmentation, data and seed with ``train_offsets:
    center``, scored by :func:`clean_offset_table`; its rows are appended to
    ``protocol.per_offset`` (``train_offsets`` = "center"): the cross-session table's
    "trained without shift". The twin is not logged as a model.

    Returns
    -------
    DataFrame or None
        The twin's rows; None when the run has no twin.
    """
    source = get_source(cfg["data"]["source"])
    if (not isinstance(protocol, GroupedProtocolResult) or protocol.per_offset is None
            or cfg["augmentation"] not in source.centre_twin_augmentations(cfg["data"])
            or cfg["augment"]["train_offsets"] != "all"):
        return None
    twin_cfg = {**cfg, "augment": {**cfg["augment"], "train_offsets": "center"}}
    twin = make_model(twin_cfg, run)
    train_model(twin_cfg, run, twin, banks, progress=progress)
    groups = source.test_groups(cfg["data"], int(cfg["subject"]), run.prepared.test)
    if groups is None:
        raise ValueError(f"source {cfg['data']['source']!r}: test_groups gave None for a run scored by "
                         "test group; expected the groups the protocol was scored on")
    rows = clean_offset_table(twin_cfg, run, twin, banks, groups)
    protocol.per_offset = pd.concat([protocol.per_offset, rows], ignore_index=True)
    return rows


@dataclass
class GroupedProtocolResult(ProtocolResult):
    """The dropout protocol scored on several test groups (a source's test sessions).

    ``per_mask`` holds every group's rows with a ``test_session`` column; ``confusion``
    and :attr:`accuracy_by_rate` (the run's ``acc_<rate>``) are the primary group's
    (the training session's own test trials); :attr:`accuracy_by_group` gives each.
    """

    primary: int | None = None
    confusion_by_group: dict[int, dict[float, np.ndarray]] = field(default_factory=dict)
    #: Clean (0 %) accuracy per (test_session, row, col) offset alone; ``centre`` marks the centred patch.
    per_offset: pd.DataFrame | None = None

    @classmethod
    def combine(cls, results: dict[int, ProtocolResult], primary: int | None) -> GroupedProtocolResult:
        """One result from each group's; ``primary`` must be one of them (else the first)."""
        if primary not in results:
            primary = next(iter(results))
        per_mask = pd.concat(
            [r.per_mask.assign(test_session=g) for g, r in results.items()], ignore_index=True
        )
        return cls(per_mask=per_mask, confusion=results[primary].confusion, primary=primary,
                   confusion_by_group={g: r.confusion for g, r in results.items()})

    @property
    def accuracy_by_rate(self) -> dict[float, float]:
        if self.primary is None:
            raise ValueError("GroupedProtocolResult.primary is None; expected the primary group "
                             "(GroupedProtocolResult.combine sets it)")
        return self.accuracy_by_group[self.primary]

    @property
    def accuracy_by_group(self) -> dict[int, dict[float, float]]:
        """``{group: {rate: mean over masks}}``."""
        means = self.per_mask.groupby(["test_session", "rate"])["accuracy"].mean()
        out: dict[int, dict[float, float]] = {}
        for (g, rate), acc in means.items():
            out.setdefault(int(g), {})[float(rate)] = float(acc)
        return out


def rate_metric_name(rate: float) -> str:
    """``acc_0``, ``acc_10``, ``acc_25``... (percent, as MLflow metric keys)."""
    return f"acc_{round(rate * 100):d}"


def log_run(
    logger: Any,
    cfg: dict[str, Any],
    run: RunData,
    model: torch.nn.Module,
    history: pd.DataFrame,
    protocol: ProtocolResult,
    *,
    figures: bool = True,
) -> None:
    """Log a finished run's summaries, tables, plots and weights to MLflow.

    Per-epoch metrics were logged during training; this adds ``acc_<rate>``,
    ``results/per_mask.csv`` (columns model, augmentation, subject, rate, mask,
    accuracy, n_windows), confusion matrices, the history, and the model as
    ``model/model.pt`` (name, hyper-parameters and weights:
    :func:`robustemg.models.load_model` rebuilds it).
    """
    per_mask = protocol.per_mask.assign(model=cfg["model"], augmentation=cfg["augmentation"])
    grouped = isinstance(protocol, GroupedProtocolResult)
    per_mask = per_mask[["model", "augmentation", "subject", *(["test_session"] if grouped else []),
                         "rate", "mask", "accuracy", "n_windows"]]
    logger.log_metrics({rate_metric_name(r): a for r, a in protocol.accuracy_by_rate.items()})
    if isinstance(protocol, GroupedProtocolResult):  # e.g. acc_10_test3: each test session's mean at each rate
        logger.log_metrics({f"{rate_metric_name(r)}_test{g}": a
                            for g, by_rate in protocol.accuracy_by_group.items() for r, a in by_rate.items()})
    logger.log_metrics(
        {
            "n_parameters": float(sum(p.numel() for p in model.parameters())),
            "n_train_segments": float(run.prepared.train.n_segments),
            "n_test_segments": float(run.prepared.test.n_segments),
        }
    )
    logger.log_dataframe(per_mask, "results/per_mask.csv")
    if isinstance(protocol, GroupedProtocolResult) and protocol.per_offset is not None:
        logger.log_dataframe(protocol.per_offset.assign(model=cfg["model"], augmentation=cfg["augmentation"]),
                             "results/per_offset.csv")
    logger.log_dataframe(history, "results/history.csv")
    for rate, cm in protocol.confusion.items():
        logger.log_dataframe(pd.DataFrame(cm), f"results/confusion_{rate_metric_name(rate)}.csv")
    logger.log_model(model)
    if figures:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        from ..report import plots

        fig = plots.plot_training_curves(history)
        logger.log_figure(fig, "plots/training_curves.png")
        plt.close(fig)
        for rate in (0.0, max(protocol.confusion)):
            fig = plots.plot_confusion(protocol.confusion[rate])
            logger.log_figure(fig, f"plots/confusion_{rate_metric_name(rate)}.png")
            plt.close(fig)


def run_tags(cfg: dict[str, Any], run: RunData) -> dict[str, str]:
    """Tags that identify a run's inputs (data source and fingerprint)."""
    from ..data import fingerprint

    return {
        "model": cfg["model"],
        "augmentation": cfg["augmentation"],
        "subject": str(cfg["subject"]),
        "data_source": cfg["data"]["source"],
        "data_file": str(run.path),
        "data_fingerprint": fingerprint(run.path),
        "fs": f"{run.fs:g}",
    }


def run_experiment(
    cfg: dict[str, Any],
    *,
    logger: Any | None = None,
    progress: bool = True,
    output_dir: str | os.PathLike | None = None,
) -> RunResult:
    """Load, prepare, train and test one (model, augmentation, subject) run.

    Parameters
    ----------
    cfg : dict
        A resolved run config (:func:`robustemg.experiment.config.load_run_config`).
    logger : robustemg.experiment.tracking.RunLogger, optional
        Receives parameters, tags, per-epoch metrics and the results.
    progress : bool
        Progress bars for training and testing.
    output_dir : path-like, optional
        Where the training checkpoint is kept (a temporary folder by default).

    Returns
    -------
    RunResult
    """
    t0 = time.perf_counter()
    run = load_run_data(cfg)
    banks = make_banks(cfg, run.n_grids)
    model = make_model(cfg, run)
    if logger is not None:
        logger.log_params(cfg)
        logger.set_tags(run_tags(cfg, run))
    with tempfile.TemporaryDirectory() as scratch:
        ckpt = Path(output_dir or scratch) / "checkpoint.pt"
        t1 = time.perf_counter()
        history = train_model(
            cfg, run, model, banks, logger=logger, checkpoint_path=ckpt, progress=progress
        )
    t2 = time.perf_counter()
    protocol = evaluate_model(cfg, run, model, banks, progress=progress)
    t3 = time.perf_counter()
    seconds = {**run.seconds, "setup": t1 - t0, "train": t2 - t1, "test": t3 - t2}
    if logger is not None:
        logger.log_metrics({f"seconds_{k}": v for k, v in seconds.items()})
        log_run(logger, cfg, run, model, history, protocol)
    faults = run_faults(cfg, run, model, logger=logger, progress=progress)
    if faults is not None:
        seconds["faults"] = time.perf_counter() - t3
    return RunResult(config=cfg, history=history, protocol=protocol, model=model, seconds=seconds,
                     faults=faults)


def run_faults(
    cfg: dict[str, Any],
    run: RunData,
    model: Decoder,
    *,
    logger: Any | None = None,
    progress: bool = True,
) -> Any:
    """The fault protocol of a finished run when its grid file asks for it (``faults:``).

    Returns None when ``faults.enabled`` is false or the run's model or
    augmentation is not in ``faults.models`` / ``faults.augmentations``; else the
    :class:`robustemg.faults.protocol.FaultResult`, logged to ``logger``.
    """
    from ..faults.protocol import run_fault_protocol

    f = cfg["faults"]
    if not f["enabled"] or cfg["augmentation"] not in f["augmentations"] or cfg["model"] not in f["models"]:
        return None
    return run_fault_protocol(cfg, run, model, make_banks(cfg, run.n_grids), logger=logger, progress=progress)


def masks_for_figure(banks: augment.MaskBanks) -> dict[float, np.ndarray]:
    """The first test mask of each rate, grid 0: the paper's Figure 1."""
    return {rate: np.asarray(banks.test[rate])[0, 0] for rate in sorted(banks.test)}
