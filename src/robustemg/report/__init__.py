"""Tables and figures of the paper from per-mask results.

- :mod:`robustemg.report.tables`: Tables I-IV (accuracy and significance per model),
  bootstrap intervals, per-subject tables, the comparison with the paper, and
  Markdown / LaTeX / HTML export.
- :mod:`robustemg.report.significance`: significance tables with their caption
  (unit, test), resolution line and constant-side caveat; our markers at both units
  beside the paper's.
- :mod:`robustemg.report.plots`: accuracy lines, per-rate boxes with markers, the
  dropout masks (Fig. 1), confusion matrices, training curves, RMS heat maps, traces,
  the label timeline and the shift patches.
- :mod:`robustemg.report.paper`: the paper's published Tables I-IV as data.
"""

# Names resolve on first use (PEP 562): `from robustemg.report.headline import ...` (what `grid`
# prints) then loads no matplotlib, which `plots` imports.
_WHERE = {
    "paper_accuracy": "paper",
    "paper_significance": "paper",
    "gesture_rms": "plots",
    "plot_accuracy_lines": "plots",
    "plot_confusion": "plots",
    "plot_dropout_masks": "plots",
    "plot_label_timeline": "plots",
    "plot_rate_boxes": "plots",
    "plot_rms_heatmaps": "plots",
    "plot_shift_patches": "plots",
    "plot_traces": "plots",
    "plot_training_curves": "plots",
    "SignificanceReport": "significance",
    "paper_significance_comparison": "significance",
    "significance_report": "significance",
    "accuracy_table": "tables",
    "augmentation_label": "tables",
    "bootstrap_ci_table": "tables",
    "check_per_mask": "tables",
    "comparison_table": "tables",
    "format_ci_table": "tables",
    "paired_comparison_table": "tables",
    "paper_comparison": "tables",
    "per_subject_table": "tables",
    "rate_label": "tables",
    "rate_samples": "tables",
    "resolve_unit": "tables",
    "significance_table": "tables",
    "subject_average": "tables",
    "subject_means": "tables",
    "to_html": "tables",
    "to_latex": "tables",
    "to_markdown": "tables",
}


__all__ = [
    "paper_accuracy",
    "paper_significance",
    "gesture_rms",
    "plot_accuracy_lines",
    "plot_confusion",
    "plot_dropout_masks",
    "plot_label_timeline",
    "plot_rate_boxes",
    "plot_rms_heatmaps",
    "plot_shift_patches",
    "plot_traces",
    "plot_training_curves",
    "SignificanceReport",
    "paper_significance_comparison",
    "significance_report",
    "accuracy_table",
    "augmentation_label",
    "bootstrap_ci_table",
    "check_per_mask",
    "comparison_table",
    "format_ci_table",
    "paired_comparison_table",
    "paper_comparison",
    "per_subject_table",
    "rate_label",
    "rate_samples",
    "resolve_unit",
    "significance_table",
    "subject_average",
    "subject_means",
    "to_html",
    "to_latex",
    "to_markdown",
]


def __getattr__(name: str):
    if name in _WHERE:
        import importlib

        value = getattr(importlib.import_module(f"robustemg.report.{_WHERE[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'robustemg.report' has no attribute {name!r}")
