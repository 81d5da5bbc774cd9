"""The summary notebook's sections: each builds its tables and plots, writes them, and returns what its cell shows.

The summary notebook (``notebooks/summary.ipynb``) reads like the paper: one short call
per section, whose result Jupyter displays (:class:`Shown`). The loops over views
(training x test session), models and augmentations, the file names and the formats
(Markdown, LaTeX, HTML, CSV, PNG) live here, so that the notebook, the ``summary``
command and a user's own script produce the same files.

The inputs are plain tables: the grid's per-mask accuracies and, for the sessions and
fault sections, the tables :mod:`robustemg.orchestration.summary` reads from the runs
(``load_offset_results``, ``load_fault_results``), so this module never touches the
tracking store.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from . import faults as fault_report
from . import paper, plots, sessions, significance, tables
from .paper import PAPER_MODELS

__all__ = [
    "Shown",
    "SummaryInputs",
    "summary_inputs",
    "view_tag",
    "paper_tables",
    "accuracy_lines",
    "rate_boxes",
    "per_subject",
    "models_side_by_side",
    "session_tables",
    "fault_tables",
]

#: Resolution of every PNG the summary writes.
DPI = 120


class Shown:
    """What one section shows, in order: Markdown text, printed text, tables and figures.

    Jupyter displays it as the cell's result (``_ipython_display_``): Markdown rendered,
    tables as HTML, figures as images (each figure closed once shown, so the inline
    backend does not show it a second time). Outside Jupyter, ``str()`` lists the items.

    Attributes
    ----------
    items : list of (str, object)
        ``("markdown", str)``, ``("text", str)``, ``("table", DataFrame)`` or
        ``("figure", matplotlib.figure.Figure)``.
    """

    def __init__(self) -> None:
        self.items: list[tuple[str, Any]] = []

    def markdown(self, text: str) -> None:
        self.items.append(("markdown", text))

    def text(self, text: str) -> None:
        self.items.append(("text", text))

    def table(self, frame: pd.DataFrame) -> None:
        self.items.append(("table", frame))

    def figure(self, fig: Any) -> None:
        self.items.append(("figure", fig))

    def _ipython_display_(self) -> None:
        import matplotlib.pyplot as plt
        from IPython.display import Markdown, display

        for kind, value in self.items:
            if kind == "markdown":
                display(Markdown(value))
            elif kind == "text":
                print(value)
            elif kind == "figure":
                display(value)
                plt.close(value)
            else:
                display(value)

    def __str__(self) -> str:
        lines = []
        for kind, value in self.items:
            if kind in ("markdown", "text"):
                lines.append(value)
            elif kind == "table":
                lines.append(value.to_string())
            else:
                lines.append(f"[figure: {value.get_label() or 'untitled'}]")
        return "\n\n".join(lines)


@dataclass
class SummaryInputs:
    """What every section reads: the grid's settings, its per-mask table, where files go.

    Attributes
    ----------
    grid : robustemg.experiment.config.Grid
    per_mask : DataFrame
        The finished runs' per-mask accuracies (``model, augmentation, subject, rate, mask,
        accuracy``, and ``train_session, test_session`` in a grid with sessions).
    out : Path
        The summary's output folder.
    logger : RunLogger
        The summary run (the paper section logs the statistical unit).
    results : object
        The :class:`robustemg.orchestration.summary.GridResults` the table came from.
    load_offsets : callable () -> DataFrame, optional
        Reads the runs' clean per-offset scores (``load_offset_results``), called by
        :func:`session_tables` only for a grid with sessions; None: none logged.
    load_faults : callable () -> (DataFrame, DataFrame), optional
        Reads the fault protocol's per-mask accuracies and detector counts
        (``load_fault_results``), called by :func:`fault_tables`; None: no fault results.
    views : list of (train session, test session, DataFrame)
        One entry per (training, test) session pair; a grid without sessions has one
        view, ``(None, None, per_mask)``.
    unit : {"subject", "mask"}
        The statistical unit.
    tests : list of str
        ``["mann-whitney", "wilcoxon"]`` at the subject unit, ``["mann-whitney"]`` at the mask unit.
    models : list of str
        The grid's models that have results, in the grid's order.
    is_paper : bool
        The paper's database: the paper's numbers are shown beside ours.
    """

    grid: Any
    per_mask: pd.DataFrame
    out: Path
    logger: Any
    results: Any = None
    load_offsets: Callable[[], pd.DataFrame] | None = None
    load_faults: Callable[[], tuple[pd.DataFrame, pd.DataFrame]] | None = None
    views: list[tuple[Any, Any, pd.DataFrame]] = field(default_factory=list)
    unit: str = "mask"
    tests: list[str] = field(default_factory=list)
    models: list[str] = field(default_factory=list)
    is_paper: bool = False


def summary_inputs(
    grid: Any, per_mask: pd.DataFrame, *, out: Path, logger: Any, results: Any = None,
    load_offsets: Callable[[], pd.DataFrame] | None = None,
    load_faults: Callable[[], tuple[pd.DataFrame, pd.DataFrame]] | None = None,
) -> SummaryInputs:
    """:class:`SummaryInputs` of a grid's per-mask table: its session views, unit, tests and models."""
    unit = grid.stats.unit
    return SummaryInputs(
        grid=grid, per_mask=per_mask, out=Path(out), logger=logger, results=results,
        load_offsets=load_offsets, load_faults=load_faults,
        # A grid recorded in sessions (grid.session, e.g. FlexEMG): every table and plot is made
        # per (training session, test session); a grid without sessions has one view.
        views=sessions.session_views(per_mask),
        unit=unit,
        tests=["mann-whitney", "wilcoxon"] if unit == "subject" else ["mann-whitney"],
        models=[m for m in grid.axes["model"] if m in set(per_mask["model"])],
        is_paper=grid.settings["data"]["source"] == "database",
    )


def view_tag(train_s: Any, test_s: Any) -> tuple[str, str]:
    """File-name suffix of a view (empty without sessions) and its heading."""
    if train_s is None and test_s is None:
        return "", ""
    return f"_train{train_s}_test{test_s}", f" — {sessions.session_label(train_s, test_s)}"


def _model_views(inputs: SummaryInputs) -> Iterator[tuple[str, str, pd.DataFrame, str]]:
    """``(file tag, heading, view, model)`` for every view and every model with results, in order."""
    for train_s, test_s, view in inputs.views:
        tag, heading = view_tag(train_s, test_s)
        for name in inputs.models:
            yield tag, heading, view, name


#: The augmentations shown per subject and compared across models: the paper's baseline and its proposal.
COMPARED = ("0", "combined")


def _augmentations(view: pd.DataFrame, name: str) -> set[str]:
    """The augmentations ``view`` holds results of for model ``name``."""
    return set(view.loc[view["model"] == name, "augmentation"])


def _save(fig: Any, path: Path) -> None:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")


def paper_tables(inputs: SummaryInputs, *, headline: str) -> Shown:
    """Tables I-IV: per model and view, accuracy and significance (Markdown, LaTeX, HTML), the tests, bootstrap CIs.

    ``headline`` is the table ``grid`` and ``summary`` print (shown first). On the paper's
    database the paper's numbers and markers are shown beside ours.
    """
    shown, out, unit = Shown(), inputs.out, inputs.unit
    origin = "set in the grid file" if inputs.grid.stats.unit_from_file else "the default for this grid"
    shown.markdown(f"Statistical unit: **{unit}** ({origin}).")
    shown.text(headline)
    if unit == "subject":
        shown.markdown(significance.WHICH_TEST)
    for train_s, test_s, view in inputs.views:
        tag, heading = view_tag(train_s, test_s)
        for name in inputs.models:
            acc = tables.accuracy_table(view, name)
            shown.markdown(f"### {name}: accuracy (mean over subjects and test masks){heading}")
            shown.markdown(tables.to_markdown(acc.round(3)))
            written: dict[str, tuple[pd.DataFrame, str | None, str]] = {
                "accuracy": (acc.round(3), None, tables.to_markdown(acc.round(3)))}
            for test in inputs.tests:
                report = significance.significance_report(view, name, unit=unit, test=test)
                shown.markdown(report.to_markdown())
                label = "significance" if test == "mann-whitney" else "significance_wilcoxon"
                written[label] = (report.table, report.caption, report.to_markdown())
                report.comparisons.to_csv(out / f"{name}{tag}_{label}_tests.csv")
            for label, (frame, caption, markdown) in written.items():
                (out / f"{name}{tag}_{label}.md").write_text(markdown)
                (out / f"{name}{tag}_{label}.tex").write_text(tables.to_latex(frame, caption=caption))
                (out / f"{name}{tag}_{label}.html").write_text(tables.to_html(frame))
            tables.bootstrap_ci_table(view, name, unit=unit).to_csv(out / f"{name}{tag}_bootstrap_ci.csv")
            if inputs.is_paper and name in PAPER_MODELS:  # the paper published no LDA baseline
                shown.markdown(f"### {name}: ours vs the paper{heading}")
                cmp = tables.paper_comparison(acc, name)
                shown.markdown(tables.to_markdown(cmp.round(3)))
                cmp.to_csv(out / f"{name}{tag}_paper_comparison.csv")
                number = paper.PAPER_TABLE_NUMBERS[("significance", name)]
                shown.markdown(f"**{name}: Mann-Whitney markers, the paper's Table {number} beside ours "
                               "at the subject and the mask unit**")
                sig_cmp = significance.paper_significance_comparison(view, name)
                shown.markdown(tables.to_markdown(sig_cmp))
                sig_cmp.to_csv(out / f"{name}{tag}_paper_significance_comparison.csv")
    return shown


def accuracy_lines(inputs: SummaryInputs) -> Shown:
    """Accuracy against the test dropout rate, one line per augmentation, per model and view."""
    shown = Shown()
    for tag, _, view, name in _model_views(inputs):
        fig = plots.plot_accuracy_lines(view, name, unit=inputs.unit)
        _save(fig, inputs.out / f"{name}{tag}_lines.png")
        shown.figure(fig)
    return shown


def rate_boxes(inputs: SummaryInputs) -> Shown:
    """The combined model's accuracy at each rate, one value per statistical unit, with the tests' markers."""
    shown = Shown()
    for tag, _, view, name in _model_views(inputs):
        augs = _augmentations(view, name)
        aug = "combined" if "combined" in augs else sorted(augs)[-1]
        for test in inputs.tests:
            fig = plots.plot_rate_boxes(view, name, augmentation=aug, unit=inputs.unit, test=test)
            suffix = "" if test == "mann-whitney" else "_wilcoxon"
            _save(fig, inputs.out / f"{name}{tag}_boxes_{aug}{suffix}.png")
            shown.figure(fig)
    return shown


def per_subject(inputs: SummaryInputs) -> Shown:
    """Accuracy per subject of the 0% and combined models, per view."""
    shown = Shown()
    for _, heading, view, name in _model_views(inputs):
        augs = _augmentations(view, name)
        for aug in [a for a in COMPARED if a in augs]:
            shown.markdown(f"**{name}, augmentation {aug}{heading}**")
            shown.table(tables.per_subject_table(view, name, aug).round(3))
    return shown


def models_side_by_side(inputs: SummaryInputs) -> Shown:
    """The models side by side at the 0% and combined augmentations: accuracy, significance, lines."""
    shown, out = Shown(), inputs.out
    for train_s, test_s, view in inputs.views:
        tag, heading = view_tag(train_s, test_s)
        for aug in [a for a in COMPARED if a in set(tables.check_per_mask(view)["augmentation"])]:
            label = tables.augmentation_label(aug)
            acc = tables.model_comparison_table(view, aug)
            sig = tables.model_comparison_table(view, aug, significance=True, unit=inputs.unit)
            shown.markdown(f"### {label}: accuracy by model{heading}")
            shown.markdown(tables.to_markdown(acc.round(3)))
            shown.markdown(f"### {label}: significance vs 0% by model{heading}")
            shown.markdown(tables.to_markdown(sig))
            (out / f"models{tag}_{aug}_accuracy.md").write_text(tables.to_markdown(acc.round(3)))
            (out / f"models{tag}_{aug}_significance.md").write_text(tables.to_markdown(sig))
            fig = plots.plot_model_lines(view, aug)
            _save(fig, out / f"models{tag}_{aug}_lines.png")
            shown.figure(fig)
    return shown


def session_tables(inputs: SummaryInputs) -> Shown:
    """Within and across sessions: dropout by (training, test) session, and the cross-session table.

    The cross-session table comes from the runs' clean per-offset scores
    (``inputs.load_offsets``), read only for a grid with sessions.
    """
    shown, out, per_mask = Shown(), inputs.out, inputs.per_mask
    if "test_session" not in per_mask.columns:
        shown.text("this grid has no test sessions")
        return shown
    drop = sessions.dropout_session_table(per_mask)
    shown.markdown("### Accuracy under dropout, within and across sessions")
    shown.markdown(tables.to_markdown(drop.round(3)))
    (out / "sessions_dropout.md").write_text(tables.to_markdown(drop.round(3)))
    drop.to_csv(out / "sessions_dropout.csv")
    per_offset = inputs.load_offsets() if inputs.load_offsets is not None else None
    if per_offset is None or per_offset.empty:
        shown.text("no run of this grid logged results/per_offset.csv")
        return shown
    cross = sessions.cross_session_table(per_offset)
    shown.markdown("### Cross-session table: clean accuracy by training and test session")
    shown.markdown(tables.to_markdown(cross.round(3)))
    (out / "sessions_cross.md").write_text(tables.to_markdown(cross.round(3)))
    cross.to_csv(out / "sessions_cross.csv")
    per_offset.to_csv(out / "per_offset.csv", index=False)
    return shown


def fault_tables(inputs: SummaryInputs) -> Shown:
    """Contact faults: accuracy per fault type, rate and handling; augmentations compared; the monitor's recall.

    From ``inputs.load_faults``: the fault protocol's per-mask accuracies and the
    detector's counts (empty where no run has a fault protocol).
    """
    shown, out = Shown(), inputs.out
    if inputs.load_faults is None:
        fault_per_mask, fault_detection = pd.DataFrame(), pd.DataFrame()
    else:
        fault_per_mask, fault_detection = inputs.load_faults()
    if fault_per_mask.empty:
        shown.text("no run of this grid has fault results")
        return shown
    # A grid with sessions: one fault table per training session (faults on its own test trials).
    by_session = (fault_per_mask.groupby("train_session", sort=True) if "train_session" in fault_per_mask.columns
                  else [(None, fault_per_mask)])
    for train_s, part in by_session:
        tag, heading = ("", "") if train_s is None else (f"_train{train_s}", f", trained and tested on session {train_s}")
        for (name, aug), _ in part.groupby(["model", "augmentation"], sort=False):
            shown.markdown(f"### {name}, augmentation {aug}{heading}: accuracy under contact faults")
            table = fault_report.fault_table(part, name, aug)
            shown.table(table.round(3))
            table.to_csv(out / f"{name}_aug{aug}{tag}_faults.csv")
            fig = fault_report.plot_fault_accuracy(part, name, aug)
            _save(fig, out / f"{name}_aug{aug}{tag}_faults.png")
            shown.figure(fig)
        # Per model, the augmentations side by side (0, combined, faults+combined: does training
        # on realistic faults buy robustness to them, and to the held-out ones?).
        for name in dict.fromkeys(part["model"]):
            compared = fault_report.fault_comparison(part, name)
            if compared.empty or compared.columns.get_level_values("augmentation").nunique() < 2:
                continue
            shown.markdown(f"### {name}{heading}: augmentations compared under contact faults")
            shown.table(compared.round(3))
            compared.to_csv(out / f"{name}{tag}_faults_by_augmentation.csv")
    if not fault_detection.empty:
        shown.markdown("### Quality monitor: precision and recall by fault type and rate")
        det = fault_report.detector_table(fault_detection)
        shown.table(det.round(3))
        det.to_csv(out / "fault_detector.csv")
    return shown
