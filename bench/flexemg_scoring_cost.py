"""What one dropout-protocol mask costs on the FlexEMG recordings, and what it does not depend on.

Scores an untrained model of ``params/flexemg.yaml`` (weights do not change the time) on
subject 1's session-1 test trials (10 trials, 200 s at 1 kHz) at one rate, a few masks and the
centre patch, at two window steps, and prints the seconds per mask and test session, and what
one run's protocol (every rate's masks x test sessions x shifts of the grid file) costs at that
rate. The dense trunk runs over whole segments, so the step hardly changes the time: the
protocol's cost follows the test data x masks x shifts (docs/flexemg.md).

Run: ``PYTHONPATH=src python bench/flexemg_scoring_cost.py [--model cnn3d] [FLEXEMG_FOLDER]``
(default folder ``../shared/real/flexemg``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line  # noqa: E402
from robustemg.augmentation.masks import resolve_offsets  # noqa: E402
from robustemg.evaluation.protocol import evaluate_dropout  # noqa: E402
from robustemg.experiment import run as experiment  # noqa: E402
from robustemg.experiment.config import load_run_config  # noqa: E402
from robustemg.sources import get_source  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", nargs="?", default=str(ROOT.parent / "shared" / "real" / "flexemg"))
    parser.add_argument("--model", default="cnn3d", choices=["cnn3d", "capsnet3d"])
    parser.add_argument("--masks", type=int, default=4, help="test masks timed per step")
    parser.add_argument("--grid-file", default=str(ROOT / "params" / "flexemg.yaml"))
    args = parser.parse_args()
    settings = yaml.safe_load(Path(args.grid_file).read_text())
    settings["data"]["folder"] = args.folder
    with tempfile.TemporaryDirectory() as tmp:
        grid_file = Path(tmp) / "grid.yaml"
        grid_file.write_text(yaml.safe_dump(settings))
        print(machine_line(torch.get_num_threads()))
        for step_s in (0.05, 0.2):
            cfg = load_run_config(grid_file, model=args.model, augmentation="0", subject=1, session=1,
                                  overrides={"windows.step_s": step_s, "augment.n_test_masks": args.masks})
            run = experiment.load_run_data(cfg)
            banks = experiment.make_banks(cfg, run.n_grids)
            model = experiment.make_model(cfg, run).eval()
            groups = get_source("flexemg").test_groups(cfg["data"], 1, run.prepared.test)
            test = run.prepared.test.select(groups[1])
            start = time.perf_counter()
            evaluate_dropout(model, test, banks, window_samples=run.window_samples, step_samples=run.step_samples,
                             rates=[0.25], offsets=experiment.run_offsets(cfg, "center"),
                             batch_size=cfg["evaluate"]["batch_size"], progress=False)
            per_mask = (time.perf_counter() - start) / args.masks
            n_sessions = len(groups)
            every_shift = resolve_offsets(experiment.run_offsets(cfg, "all"), test.emg.shape[-2:], run.patch)
            n_shifts = len(every_shift) if settings["evaluate"]["offsets"] == "all" else 1
            n_masks = 1 + 4 * settings["augment"]["n_test_masks"]
            print(f"{args.model} step {step_s * 1e3:.0f} ms: {per_mask:.2f} s per mask and test session "
                  f"({test.n_segments} segments x {test.n_samples} samples); one run of {Path(args.grid_file).name} "
                  f"({n_masks} masks x {n_sessions} sessions x {n_shifts} shifts): "
                  f"{per_mask * n_masks * n_sessions * n_shifts / 60:.0f} min")


if __name__ == "__main__":
    main()
