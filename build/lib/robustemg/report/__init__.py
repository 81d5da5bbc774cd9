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

from robustemg.report.paper import paper_accuracy, paper_significance
from robustemg.report.plots import (
    gesture_rms,
    plot_accuracy_lines,
    plot_confusion,
    plot_dropout_masks,
    plot_label_timeline,
    plot_rate_boxes,
    plot_rms_heatmaps,
    plot_shift_patches,
    plot_traces,
    plot_training_curves,
)
from robustemg.report.significance import (
    SignificanceReport,
    paper_significance_comparison,
    significance_report,
)
from robustemg.report.tables import (
    accuracy_table,
    augmentation_label,
    bootstrap_ci_table,
    check_per_mask,
    comparison_table,
    format_ci_table,
    paired_comparison_table,
    paper_comparison,
    per_subject_table,
    rate_label,
    rate_samples,
    resolve_unit,
    significance_table,
    subject_average,
    subject_means,
    to_html,
    to_latex,
    to_markdown,
)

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
