"""What a person sees in the MLflow UI: screenshots of the printed links in headless Chromium.

Builds a temporary store with a small fake grid (3 models x 2 augmentations, one subject:
FINISHED training runs with ``acc_*`` metrics under a ``grid ...`` parent, and a summary run
with the headline metrics, made with the project's own functions), starts
``python -m robustemg ui`` on it, and screenshots, with a fresh browser profile each:
the accuracy view link, the summary view link and the summary run's page. Prints each PNG's
path; look at them. Needs Debian's ``chromium`` (``apt-get install -y chromium``); not run in CI.

    PYTHONPATH=src .venv/bin/python bench/ui_check.py --port 5099 --out /tmp/ui-check
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

CHROMIUM = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--window-size=1600,1000", "--virtual-time-budget=15000"]


def fill_store(uri: str) -> tuple[str, str]:
    """A fake finished grid and its summary run; returns (experiment id, summary run id)."""
    from robustemg.core.paths import repo_root
    from robustemg.experiment.config import load_grid
    from robustemg.experiment.tracking import (
        RunLogger,
        get_or_create_experiment,
        make_client,
        set_accuracy_view,
    )
    from robustemg.orchestration.summary import log_headline, summary_run_name, summary_run_tags

    grid = load_grid(repo_root() / "params" / "smoke.yaml")
    client = make_client(uri)
    experiment_id = get_or_create_experiment(grid.name, uri)
    rates = (0.0, 0.1, 0.25, 0.5, 0.75)
    set_accuracy_view(client, experiment_id, rates)
    parent = client.create_run(experiment_id, run_name=f"grid {time.strftime('%Y-%m-%d %H:%M:%S')}",
                               tags={"kind": "grid", "grid": grid.name})
    rows = []
    for model in ("cnn3d", "capsnet3d", "lda"):
        for aug in ("0", "combined"):
            run = client.create_run(experiment_id, run_name=f"{model}-aug{aug}-s1", tags={
                "kind": "run", "grid": grid.name, "model": model, "augmentation": aug, "subject": "1",
                "mlflow.parentRunId": parent.info.run_id})
            for rate in rates:
                for mask in range(3):
                    acc = 0.85 - rate * (0.6 if aug == "0" else 0.3) + 0.01 * mask
                    rows.append((model, aug, 1, rate, mask, acc, 100))
                client.log_metric(run.info.run_id, f"acc_{round(rate * 100)}", 0.86 - rate * 0.45)
            client.set_terminated(run.info.run_id)
    client.set_terminated(parent.info.run_id)
    per_mask = pd.DataFrame(rows, columns=["model", "augmentation", "subject", "rate", "mask", "accuracy", "n_windows"])
    logger = RunLogger.open(tracking_uri=uri, experiment_name=grid.name, run_name=summary_run_name(),
                            tags=summary_run_tags(grid, "jupyter"))
    print(log_headline(logger, grid, per_mask))
    logger.close()
    return experiment_id, logger.run_id


def screenshot(url: str, png: Path) -> None:
    profile = tempfile.mkdtemp(prefix="chromium-")
    try:
        subprocess.run([*CHROMIUM, f"--user-data-dir={profile}", f"--screenshot={png}", url],
                       capture_output=True, timeout=120)
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    print(f"  {png}: {url}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=5099)
    parser.add_argument("--out", default=tempfile.mkdtemp(prefix="ui-check-"))
    args = parser.parse_args()
    if shutil.which("chromium") is None:
        sys.exit("bench/ui_check.py: no chromium on PATH (apt-get install -y chromium)")
    from robustemg.experiment.tracking import SUMMARY_VIEW, runs_table_url
    from robustemg.orchestration.ui import wait_until_up

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ui-store-") as tmp:
        uri = f"sqlite:///{tmp}/mlflow.db"
        experiment_id, summary_id = fill_store(uri)
        ui = subprocess.Popen([sys.executable, "-m", "robustemg", "ui", "--tracking-uri", uri, "--port", str(args.port)],
                              start_new_session=True)
        try:
            base = f"http://127.0.0.1:{args.port}"
            wait_until_up(base, ui)
            screenshot(runs_table_url(base, experiment_id), out / "accuracy_view.png")
            screenshot(runs_table_url(base, experiment_id, view=SUMMARY_VIEW), out / "summary_view.png")
            screenshot(f"{base}/#/experiments/{experiment_id}/runs/{summary_id}?workflowType=machine_learning",
                       out / "summary_run.png")
        finally:
            import os
            import signal

            os.killpg(ui.pid, signal.SIGINT)
            ui.wait(timeout=30)


if __name__ == "__main__":
    main()
