"""The notebook suite end to end: clean committed notebooks, the smoke grid through papermill, the summary."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient
from scipy.stats import mannwhitneyu

from robustemg.experiment.config import load_grid
from robustemg.models import load_model
from robustemg.orchestration.kernel import KERNEL_NAME, ensure_kernel
from robustemg.orchestration.local import run_grid
from robustemg.orchestration.summary import run_summary

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
#: The paper's significance bands, strictest first.
_BANDS = ((0.0001, "****"), (0.001, "***"), (0.01, "**"), (0.05, "*"))


def _markdown_rows(table: str) -> dict[str, list[str]]:
    """A Markdown table's body as {first cell: the other cells}, Markdown escapes removed."""
    lines = [line for line in table.splitlines() if line.startswith("|")][2:]  # header, rule
    cells = [[c.strip().replace("\\*", "*") for c in line.strip("|").split("|")] for line in lines]
    return {row[0]: row[1:] for row in cells}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_notebooks_have_no_outputs_and_one_parameters_cell(path):
    book = json.loads(path.read_text())
    code = [c for c in book["cells"] if c["cell_type"] == "code"]
    assert code, f"{path.name} has no code"
    for cell in code:
        assert not cell.get("outputs"), f"{path.name} is committed with outputs"
        assert cell.get("execution_count") is None, f"{path.name} is committed with execution counts"
    tagged = [c for c in book["cells"] if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1, f"{path.name} needs exactly one cell tagged 'parameters'"
    assert book["metadata"]["kernelspec"]["name"] == "robustemg"
    # nbformat 4.5 cells carry unique ids (a cell without one draws a warning on every read).
    ids = [c.get("id") for c in book["cells"]]
    assert None not in ids and len(set(ids)) == len(ids), f"{path.name}: cells without a unique id"


def test_notebook_suite_is_complete():
    assert {p.stem for p in NOTEBOOKS} >= {"train_evaluate", "summary", "explore_data"}


@pytest.fixture(scope="module")
def smoke_grid(tmp_path_factory, smoke_grid_file, sqlite_store):
    """The smoke grid run once through papermill into a temporary store."""
    tmp = tmp_path_factory.mktemp("smoke")
    uri = sqlite_store(tmp / "mlflow.db")
    grid = load_grid(smoke_grid_file(tmp))
    report = run_grid(grid, tracking_uri=uri, output_root=tmp / "outputs", progress=False)
    return grid, uri, report, tmp


@pytest.mark.slow
def test_smoke_grid_runs_every_notebook_and_logs_everything(smoke_grid):
    grid, uri, report, tmp = smoke_grid
    assert [o.status for o in report.outcomes] == ["FINISHED"] * len(grid.runs), report.outcomes
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(grid.name)
    runs = client.search_runs([experiment.experiment_id])
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(children) == len(grid.runs)
    for run in children:
        data = run.data
        assert run.info.status == "FINISHED"
        for rate in (0, 10, 25, 50, 75):
            assert 0.0 <= data.metrics[f"acc_{rate}"] <= 1.0
        assert data.params["train.epochs"] == "2"
        assert data.params["model"] == data.tags["model"]
        for tag in ("git_commit", "param_hash", "data_fingerprint", "augmentation", "subject"):
            assert data.tags.get(tag), f"tag {tag} missing"
        history = client.get_metric_history(run.info.run_id, "train_loss")
        assert [m.step for m in history] == [1, 2]
        local = Path(client.download_artifacts(run.info.run_id, "", str(tmp / run.info.run_id)))
        per_mask = pd.read_csv(local / "results" / "per_mask.csv")
        assert len(per_mask) == 5 * 3  # 5 rates x 3 test masks (smoke)
        assert set(per_mask.columns) >= {"model", "augmentation", "subject", "rate", "mask", "accuracy"}
        model = load_model(local / "model" / "model.pt")  # rebuilt from the file alone
        assert model.name == data.tags["model"] and not model.training
        assert (local / "notebook" / "train_evaluate.ipynb").exists()
        assert (local / "plots" / "training_curves.png").stat().st_size > 1000
        assert (local / "results" / "confusion_acc_0.csv").exists()


@pytest.mark.slow
def test_rerun_skips_finished_runs(smoke_grid):
    grid, uri, _, tmp = smoke_grid
    again = run_grid(grid, tracking_uri=uri, output_root=tmp / "outputs2", progress=False)
    assert [o.status for o in again.outcomes] == ["SKIPPED"] * len(grid.runs)


@pytest.mark.slow
def test_grid_command_on_a_finished_grid_prints_the_accuracy_table_and_link(smoke_grid, capsys):
    from robustemg.cli import main

    grid, uri, _, tmp = smoke_grid
    assert main(["grid", str(grid.path), "--tracking-uri", uri, "--output-dir", str(tmp / "outputs3"),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "all 4 runs are already finished" in out
    assert "| model | augmentation | 0% | 10% | 25% | 50% | 75% |" in out
    assert "| CNN3D | 0% Augmentation |" in out and "| CapsNet3D | Combined |" in out
    assert out.rstrip().splitlines()[-2].strip().startswith("runs table:")
    assert "viewStateShareKey=accuracy&workflowType=machine_learning" in out


@pytest.mark.slow
def test_summary_builds_the_paper_tables(smoke_grid):
    grid, uri, _, tmp = smoke_grid
    outcome = run_summary(grid, tracking_uri=uri, output_root=tmp / "summary")
    assert outcome.status == "FINISHED", outcome
    client = MlflowClient(uri)
    local = Path(client.download_artifacts(outcome.run_id, "", str(tmp / "summary_dl")))
    files = {p.relative_to(local).as_posix() for p in local.rglob("*") if p.is_file()}
    for model in ("cnn3d", "capsnet3d"):
        for kind in ("accuracy", "significance"):
            assert any(f.endswith(f"{model}_{kind}.md") for f in files), files
        assert any(f.endswith(f"{model}_lines.png") for f in files)
    metrics = client.get_run(outcome.run_id).data.metrics  # the headline figures, for the UI
    assert {f"acc_{m}_aug{a}_{r}" for m in ("cnn3d", "capsnet3d") for a in ("0", "combined")
            for r in (0, 10, 25, 50, 75)} <= set(metrics)
    assert client.get_run(outcome.run_id).info.run_name.startswith("summary ")
    table = next(local.rglob("cnn3d_accuracy.md")).read_text()
    assert "0% Augmentation" in table and "Combined" in table and "75%" in table
    # The significance table's markers, recomputed here from the per-mask accuracies it
    # logged: scipy's two-sided Mann-Whitney U of each rate against 0% (mask unit: one
    # subject), Bonferroni over the row's 4 rates, the paper's bands.
    per_mask = pd.read_csv(next(local.rglob("per_mask.csv")))
    rows = _markdown_rows(next(local.rglob("cnn3d_significance.md")).read_text())
    assert list(rows) == ["0% Augmentation", "Combined"]
    for label, aug in (("0% Augmentation", "0"), ("Combined", "combined")):
        mine = per_mask[(per_mask["model"] == "cnn3d") & (per_mask["augmentation"].astype(str) == aug)]
        base = mine[mine["rate"] == 0.0]["accuracy"].to_numpy()
        want = ["-"]
        for rate in (0.1, 0.25, 0.5, 0.75):
            other = mine[mine["rate"] == rate]["accuracy"].to_numpy()
            assert base.size == other.size == 3
            p = mannwhitneyu(base, other, alternative="two-sided").pvalue
            p = 1.0 if np.isnan(p) else min(1.0, 4 * p)  # nan: every value equal
            want.append(next((m for limit, m in _BANDS if p < limit), "ns"))
        assert rows[label] == want, (label, rows[label], want)


@pytest.mark.slow
def test_explore_notebook_runs_on_a_smoke_subject(tmp_path, smoke_grid_file):
    import papermill

    grid_file = smoke_grid_file(tmp_path)
    out = tmp_path / "explore.ipynb"
    ensure_kernel()
    papermill.execute_notebook(
        str(REPO / "notebooks" / "explore_data.ipynb"), str(out), cwd=str(REPO / "notebooks"),
        parameters={"params_file": str(grid_file), "subject": 1, "gestures": [0, 1]},
        kernel_name=KERNEL_NAME, progress_bar=False,
    )
    book = json.loads(out.read_text())
    images = [o for c in book["cells"] for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 5, "traces, RMS maps, timeline, shift patches and masks should all be drawn"
