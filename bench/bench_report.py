"""Time the summary's tables and plots on a paper-size per-mask frame.

Paper size: 2 models x 6 augmentations x 19 subjects x 5 rates x 30 masks = 34,200
rows. The accuracies are random numbers (a benchmark of the table code, not a
result). Prints seconds per builder.

    .venv/bin/python bench/bench_report.py
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from robustemg import report
from robustemg.report.tables import PER_MASK_COLUMNS


def paper_size_frame(seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    models = ["cnn3d", "capsnet3d"]
    augmentations = ["0", "0.1", "0.25", "0.5", "0.75", "combined"]
    subjects = [f"s{i}" for i in range(1, 21) if i != 5]
    rates = [0.0, 0.1, 0.25, 0.5, 0.75]
    index = pd.MultiIndex.from_product(
        [models, augmentations, subjects, rates, range(30)],
        names=["model", "augmentation", "subject", "rate", "mask"],
    )
    frame = index.to_frame(index=False)
    frame["accuracy"] = rng.uniform(0.0, 1.0, size=len(frame))
    frame["n_windows"] = 8000
    return frame[list(PER_MASK_COLUMNS)]


def timed(label: str, fn) -> object:
    start = time.perf_counter()
    result = fn()
    print(f"{label:<34s} {time.perf_counter() - start:7.3f} s")
    return result


def main() -> None:
    frame = paper_size_frame()
    print(f"per_mask rows: {len(frame)}")
    for model in ("cnn3d", "capsnet3d"):
        acc = timed(f"accuracy_table({model})", lambda m=model: report.accuracy_table(frame, m))
        timed(f"significance_table({model})", lambda m=model: report.significance_table(frame, m))
        timed(f"bootstrap_ci_table({model}, 2000)", lambda m=model: report.bootstrap_ci_table(frame, m))
        timed(f"paper_comparison({model})", lambda a=acc, m=model: report.paper_comparison(a, m))
        timed(f"plot_accuracy_lines({model})", lambda m=model: report.plot_accuracy_lines(frame, m))
        timed(f"plot_rate_boxes({model})", lambda m=model: report.plot_rate_boxes(frame, m))


if __name__ == "__main__":
    main()
