"""The new user's path: data pre-flight, stop-after, grid-file validation, resume, standalone runs, CLI errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from robustemg.cli import main
from robustemg.core.paths import repo_root
from robustemg.experiment.config import ConfigError, RunKey, config_hash, load_grid
from robustemg.experiment.preflight import DataCheckError, check_grid_data, check_subject_header
from robustemg.orchestration.failstop import FailureStreak, error_signature

SMOKE = repo_root() / "params" / "smoke.yaml"


def _grid_file(tmp_path: Path, edit=None, text_edit=None, name="g.yaml") -> Path:
    text = SMOKE.read_text()
    if text_edit is not None:
        text = text_edit(text)
    settings = yaml.safe_load(text) if edit is not None else None
    path = tmp_path / name
    if settings is not None:
        edit(settings)
        path.write_text(yaml.safe_dump(settings, sort_keys=False))
    else:
        path.write_text(text)
    return path


# --------------------------------------------------------------------------- item 1: data pre-flight


def _database_grid(tmp_path: Path, folder: Path, subjects=(1, 2)) -> Path:
    def edit(s):
        s["data"] = {"source": "database", "folder": str(folder), "duration_s": 0.6, "context_s": 0.1}
        s["grid"]["subject"] = list(subjects)
    return _grid_file(tmp_path, edit)


def test_preflight_names_every_missing_file_before_anything_is_created(tmp_path):
    grid = load_grid(_database_grid(tmp_path, tmp_path / "nonexist"))
    with pytest.raises(DataCheckError) as info:
        check_grid_data(grid)
    message = str(info.value)
    assert "s1.mat, s2.mat" in message and "file not found" in message and str(tmp_path / "nonexist") in message
    assert "\n" not in message


def test_grid_command_refuses_missing_data_with_exit_2_and_no_store(tmp_path, capsys):
    path = _database_grid(tmp_path, tmp_path / "nonexist")
    db = tmp_path / "store" / "mlflow.db"
    assert main(["grid", str(path), "--tracking-uri", f"sqlite:///{db}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no run was started" in err[0]
    assert not db.exists()


def test_preflight_reads_headers_of_good_and_bad_files(tmp_path, tiny_recording, write_v73, write_v5):
    folder = tmp_path / "data"
    folder.mkdir()
    write_v73(folder / "s1.mat", tiny_recording)
    write_v5(folder / "s2.mat", tiny_recording)
    assert check_subject_header(folder / "s1.mat") is None
    assert check_subject_header(folder / "s2.mat") is None
    grid = load_grid(_database_grid(tmp_path, folder))
    assert check_grid_data(grid) == 2
    # Truncated: the v7.3 header without its HDF5 body.
    (folder / "s3.mat").write_bytes((folder / "s1.mat").read_bytes()[:600])
    assert "unreadable header" in check_subject_header(folder / "s3.mat")
    missing_var = dict(tiny_recording)
    del missing_var["emg_flexors"]
    write_v5(folder / "s4.mat", missing_var)
    assert "emg_flexors" in check_subject_header(folder / "s4.mat")
    with pytest.raises(DataCheckError, match="s3.mat.*s4.mat|s4.mat.*s3.mat"):
        check_grid_data(load_grid(_database_grid(tmp_path, folder, subjects=(1, 2, 3, 4))))


# --------------------------------------------------------------------------- item 1: stop after N


def test_error_signature_ignores_paths_and_numbers():
    a = "Traceback ...\nDatabaseError: /tmp/nonexist/s1.mat: file not found"
    b = "Traceback ...\nDatabaseError: /tmp/nonexist/s12.mat: file not found"
    assert error_signature(a) == error_signature(b)
    assert error_signature(a) != error_signature("ValueError: bad lr")


def test_failure_streak_stops_only_on_leading_identical_failures():
    streak = FailureStreak(3)
    assert [streak.add("FAILED", f"E: /d/s{i}.mat missing") for i in range(3)] == [False, False, True]
    assert "first 3 runs" in streak.message()
    ok_first = FailureStreak(2)
    assert not ok_first.add("FINISHED", None)
    assert not any(ok_first.add("FAILED", "E: x") for _ in range(5))
    mixed = FailureStreak(2)
    assert not mixed.add("FAILED", "E: one") and not mixed.add("FAILED", "F: other")
    assert not mixed.add("FAILED", "E: one")
    assert not any(FailureStreak(0).add("FAILED", "E: x") for _ in range(5))


# --------------------------------------------------------------------------- issue 16 item 4: validation

_PROBES = {
    "duplicate subject": (lambda t: t.replace("subject: [1]", "subject: [1, 1]"), "'grid.subject'"),
    "duplicate model": (lambda t: t.replace("model: [cnn3d, capsnet3d]", "model: [cnn3d, cnn3d]"), "'grid.model'"),
    "duplicate yaml key": (lambda t: t + "train: {epochs: 3}\n", "duplicate key 'train'"),
    "name not a string": (lambda t: t.replace("name: smoke", "name: 42"), "'name' = 42"),
    "name ..": (lambda t: t.replace("name: smoke", 'name: ".."'), "'name' = '..'"),
    "name with /": (lambda t: t.replace("name: smoke", "name: a/b"), "'name' = 'a/b'"),
    "absurd epochs": (lambda t: t.replace("epochs: 2", "epochs: 1000000000"), "'train.epochs'"),
    "absurd n_test_masks": (lambda t: t.replace("n_test_masks: 3", "n_test_masks: 5000"), "'augment.n_test_masks'"),
    "too few masks at a rate": (
        lambda t: t.replace("n_test_masks: 3", "n_test_masks: 40").replace("evaluate: {", "evaluate: {rates: [0, 0.97], "),
        "only 20 distinct masks exist at rate 0.97",
    ),
    "window longer than segment": (lambda t: t.replace("window_s: 0.2", "window_s: 0.8"), "'windows.window_s'"),
    "0-sample step": (lambda t: t.replace("step_s: 0.02", "step_s: 0.0001"), "'windows.step_s'"),
    "fs below 2 high_hz": (lambda t: t.replace("evaluate:", "preprocess: {high_hz: 600}\nevaluate:"), "'preprocess.high_hz'"),
    "non-finite lr": (lambda t: t.replace("lr: 0.003", "lr: .inf"), "'train.lr'"),
    "unknown model option": (lambda t: t.replace("cnn3d: {width: 0.125}", "cnn3d: {width: 0.125, widht: 2}"),
                             "'model_options.cnn3d' has unknown option(s) ['widht']"),
    "unknown synthetic key": (lambda t: t.replace("rest_s: 0.6}", "rest_s: 0.6, n_gesture: 3}"),
                              "unexpected keyword argument 'n_gesture'"),
    "duration longer than a movement": (lambda t: t.replace("duration_s: 0.6", "duration_s: 2.0"), "'data.duration_s'"),
    "file tracking uri": (lambda t: t.replace("name: smoke", "name: smoke\ntracking_uri: file:///tmp/mlruns"),
                          "'tracking_uri'"),
}


@pytest.mark.parametrize("probe", sorted(_PROBES))
def test_bad_grid_values_are_refused_naming_file_and_key(tmp_path, probe):
    text_edit, expected = _PROBES[probe]
    path = _grid_file(tmp_path, text_edit=text_edit)
    assert path.read_text() != SMOKE.read_text()
    with pytest.raises(ConfigError) as info:
        load_grid(path)
    assert str(info.value).startswith(f"{path}: ")
    assert expected in str(info.value)


def test_unavailable_cuda_device_is_refused(tmp_path):
    index = torch.cuda.device_count() if torch.cuda.is_available() else 0
    path = _grid_file(tmp_path, text_edit=lambda t: t.replace("lr: 0.003", f'lr: 0.003, device: "cuda:{index}"'))
    with pytest.raises(ConfigError, match=rf"'train.device' = 'cuda:{index}'"):
        load_grid(path)


def test_shipped_grid_files_pass_validation(monkeypatch, tmp_path):
    monkeypatch.setenv("ROBUSTEMG_DATA", str(tmp_path))  # paper.yaml names its folder through it
    for path in (repo_root() / "params").glob("*.yaml"):
        assert len(load_grid(path).runs) > 0


def test_file_tracking_uri_on_the_command_line_is_refused(capsys):
    assert main(["grid", str(SMOKE), "--dry-run", "--tracking-uri", "file:///tmp/mlruns"]) == 2
    assert "--tracking-uri = 'file:///tmp/mlruns'" in capsys.readouterr().err


# --------------------------------------------------------------------------- item 5: resume


def test_retry_continues_from_the_previous_attempts_checkpoint(tmp_path, sqlite_store):
    from robustemg.experiment.tracking import get_or_create_experiment, make_client
    from robustemg.orchestration.resume import carry_checkpoint
    from robustemg.orchestration.runs import make_run_task

    uri = sqlite_store(tmp_path / "mlflow.db")
    grid = load_grid(SMOKE)
    key = grid.runs[0]
    client = make_client(uri)
    experiment = get_or_create_experiment("smoke", uri)
    killed = client.create_run(experiment).info.run_id
    client.set_terminated(killed, status="KILLED")
    old = make_run_task(grid, key, killed, uri, output_root=tmp_path / "out")
    Path(old.output_dir).mkdir(parents=True)
    torch.save({"epoch": 7, "model": {}}, Path(old.output_dir) / "checkpoint.pt")
    new_id = client.create_run(experiment).info.run_id
    new = make_run_task(grid, key, new_id, uri, output_root=tmp_path / "out", previous_run_id=killed)
    assert carry_checkpoint(client, new) == 7
    assert torch.load(Path(new.output_dir) / "checkpoint.pt", weights_only=False)["epoch"] == 7
    tags = client.get_run(new_id).data.tags
    assert tags["resumed_from_run"] == killed and tags["resumed_from_epoch"] == "7"
    # A finished previous run (a --force rerun) starts afresh.
    finished = client.create_run(experiment).info.run_id
    client.set_terminated(finished, status="FINISHED")
    done = make_run_task(grid, key, finished, uri, output_root=tmp_path / "out")
    Path(done.output_dir).mkdir(parents=True)
    torch.save({"epoch": 2}, Path(done.output_dir) / "checkpoint.pt")
    forced = make_run_task(grid, key, client.create_run(experiment).info.run_id, uri,
                           output_root=tmp_path / "out", previous_run_id=finished)
    assert carry_checkpoint(client, forced) is None
    assert not (Path(forced.output_dir) / "checkpoint.pt").exists()


# --------------------------------------------------------------------------- item 2: standalone runs


def test_params_file_is_found_from_the_repository_and_from_notebooks(tmp_path):
    from robustemg.orchestration.standalone import resolve_params_file

    expected = (repo_root() / "params" / "smoke.yaml").resolve()
    assert resolve_params_file("params/smoke.yaml", cwd=repo_root()) == expected
    assert resolve_params_file("../params/smoke.yaml", cwd=repo_root() / "notebooks") == expected
    assert resolve_params_file("params/smoke.yaml", cwd=repo_root() / "notebooks") == expected
    assert resolve_params_file("params/smoke.yaml", cwd=tmp_path) == expected
    with pytest.raises(ConfigError, match="parameter file not found"):
        resolve_params_file("params/nope.yaml", cwd=tmp_path)


def test_standalone_run_has_the_grid_childs_name_tags_and_hash(tmp_path, sqlite_store):
    from robustemg.experiment.config import load_run_config
    from robustemg.experiment.tracking import (
        EXPERIMENT_KIND,
        EXPERIMENT_KIND_TAG,
        get_or_create_experiment,
        make_client,
    )
    from robustemg.orchestration.runs import create_child_run
    from robustemg.orchestration.standalone import open_standalone_run

    uri = sqlite_store(tmp_path / "mlflow.db")
    grid = load_grid(SMOKE)
    key = RunKey("cnn3d", "combined", 1)
    cfg = load_run_config(SMOKE, model=key.model, augmentation=key.augmentation, subject=key.subject)
    logger = open_standalone_run(cfg, SMOKE, tracking_uri=uri, launcher="papermill")
    client = make_client(uri)
    run = client.get_run(logger.run_id)
    experiment_id = get_or_create_experiment(grid.name, uri)
    child = client.get_run(create_child_run(client, experiment_id, grid, key, parent_run_id=logger.run_id))
    assert run.info.run_name == child.info.run_name == key.name
    assert run.info.experiment_id == experiment_id
    same = ("kind", "grid", "grid_file", "model", "augmentation", "subject", "run_key", "param_hash")
    assert {t: run.data.tags[t] for t in same} == {t: child.data.tags[t] for t in same}
    assert run.data.tags["param_hash"] == config_hash(grid.run_config(key))
    assert run.data.tags["launcher"] == "papermill" and "mlflow.parentRunId" not in run.data.tags
    assert client.get_experiment(experiment_id).tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND


# ------------------------------------------------ a real recording is never overwritten (issue 31.1)


def _recording_folder(tmp_path, tiny_recording, write_v73) -> tuple[Path, bytes]:
    folder = tmp_path / "database"
    folder.mkdir()
    write_v73(folder / "s1.mat", tiny_recording)
    return folder, (folder / "s1.mat").read_bytes()


def test_run_synthetic_on_the_database_folder_refuses_and_leaves_the_recording(
    tmp_path, capsys, tiny_recording, write_v73
):
    folder, before = _recording_folder(tmp_path, tiny_recording, write_v73)
    grid = _database_grid(tmp_path, folder, subjects=(1,))
    code = main(["run", "--model", "lda", "--augmentation", "0", "--subject", "1",
                 "--params", str(grid), "--synthetic"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "FileExistsError" in err[0] and str(folder / "s1.mat") in err[0]
    assert "not written by the simulator" in err[0]
    assert (folder / "s1.mat").read_bytes() == before
    assert sorted(p.name for p in folder.iterdir()) == ["s1.mat"]


def test_synthetic_cache_on_the_database_folder_is_refused_before_any_run(
    tmp_path, monkeypatch, tiny_recording, write_v73
):
    folder, before = _recording_folder(tmp_path, tiny_recording, write_v73)

    def edit(s):
        s["data"] = {"source": "synthetic", "folder": None}
        s["grid"]["subject"] = [1]
    monkeypatch.setenv("ROBUSTEMG_SYNTHETIC_CACHE", str(folder))
    with pytest.raises(DataCheckError, match="data.source is synthetic.*s1.mat.*never overwritten"):
        check_grid_data(load_grid(_grid_file(tmp_path, edit)))
    assert (folder / "s1.mat").read_bytes() == before


# --------------------------------------------------------------------------- item 3/7/8: CLI


def test_run_refuses_subject_0():
    with pytest.raises(SystemExit) as info:
        main(["run", "--model", "cnn3d", "--augmentation", "0", "--subject", "0"])
    assert info.value.code == 2


def test_run_on_an_empty_data_folder_is_one_line_exit_2(tmp_path, capsys):
    assert main(["run", "--model", "cnn3d", "--augmentation", "0", "--subject", "1", "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"robustemg run: error: DatabaseError: {tmp_path}/s1.mat: file not found"]


def test_stream_refuses_a_file_that_is_not_a_state_dict(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_text("not a pickle")
    assert main(["stream", "--model-state", str(bad), "--params", str(SMOKE)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a saved model or a state_dict" in err[0]


def test_stream_refuses_mismatched_weights_in_one_line(tmp_path, capsys, smoke_grid_file):
    from robustemg.models import CNN3D

    path = tmp_path / "w.pt"
    torch.save(CNN3D(n_times=205, n_outputs=4, width=0.5, time_scale=0.5).state_dict(), path)
    smoke = smoke_grid_file(tmp_path)  # the stream loads the subject: its data go under tmp_path
    # A bare state_dict does not say which model it is: no guessing from its keys.
    assert main(["stream", "--model-state", str(path), "--params", str(smoke), "--speed", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a bare state_dict does not say which model it is: give --model" in err[0]
    argv = ["stream", "--model-state", str(path), "--model", "cnn3d", "--params", str(smoke), "--speed", "0"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "do not fit a CNN3D" in err[0] and "size mismatch" in err[0]


def test_stream_run_reference_is_checked(tmp_path, capsys, sqlite_store):
    assert main(["stream", "--run", "not-a-run"]) == 2
    assert "expected a 32-hex-digit MLflow run id" in capsys.readouterr().err
    uri = sqlite_store(tmp_path / "mlflow.db")
    assert main(["stream", "--run", "runs:/" + "0" * 32, "--tracking-uri", uri]) == 2
    assert "no such run" in capsys.readouterr().err


def test_stream_rebuilds_a_runs_config_from_its_tags_and_params(tmp_path, sqlite_store):
    from robustemg.experiment.config import load_run_config
    from robustemg.orchestration.run_lookup import parse_run_reference, run_config
    from robustemg.orchestration.standalone import open_standalone_run

    uri = sqlite_store(tmp_path / "mlflow.db")
    cfg = load_run_config(SMOKE, model="cnn3d", augmentation="0", subject=1, overrides={"train.epochs": 1})
    logger = open_standalone_run(cfg, SMOKE, tracking_uri=uri, launcher="run")
    logger.log_params(cfg)
    assert parse_run_reference(f"runs:/{logger.run_id}") == (logger.run_id, "model/model.pt")
    rebuilt = run_config(logger.client.get_run(logger.run_id))
    assert rebuilt == cfg and rebuilt["train"]["epochs"] == 1


def test_help_texts(capsys):
    for command in (["grid", "--help"], ["run", "--help"]):
        with pytest.raises(SystemExit):
            main(command)
    text = capsys.readouterr().out
    assert "issue" not in text
    assert "Every training run is logged to MLflow the same way" in " ".join(text.split())


def test_ui_workers_follow_the_core_count():
    from robustemg.orchestration.ui import ui_workers

    assert [ui_workers(n) for n in (1, 2, 4, 8, 64)] == [1, 1, 2, 4, 4]


def test_runs_table_url():
    from robustemg.experiment.tracking import runs_table_url

    view = "viewStateShareKey=accuracy&workflowType=machine_learning"
    assert runs_table_url("sqlite:////x/mlflow.db", "3") == f"http://127.0.0.1:5000/#/experiments/3/runs?{view}"
    assert runs_table_url("http://h:5055/", "3") == f"http://h:5055/#/experiments/3/runs?{view}"
    assert runs_table_url("http://h:5055/", "3", view=None) == "http://h:5055/#/experiments/3/runs?workflowType=machine_learning"


# --------------------------------------------------------------------------- item 4: summary


def test_summary_without_finished_runs_opens_no_run(tmp_path, capsys, sqlite_store):
    from mlflow import MlflowClient

    uri = sqlite_store(tmp_path / "mlflow.db")
    assert main(["summary", str(SMOKE), "--tracking-uri", uri]) == 2
    assert "run `python -m robustemg grid" in capsys.readouterr().err
    client = MlflowClient(uri)
    assert all(not client.search_runs([e.experiment_id]) for e in client.search_experiments())


def test_all_notebooks_share_one_default_grid():
    import nbformat

    defaults = set()
    for name in ("train_evaluate", "summary", "explore_data"):
        nb = nbformat.read(repo_root() / "notebooks" / f"{name}.ipynb", as_version=4)
        cell = next(c for c in nb.cells if "parameters" in c.metadata.get("tags", []))
        line = next(line for line in cell.source.splitlines() if line.startswith("params_file"))
        defaults.add(line.split("=", 1)[1].split("#")[0].strip())
    assert defaults == {'"params/demo.yaml"'}


# --------------------------------------------------------------------------- item 9: notebook as HTML


def test_notebook_html_renders_cells(tmp_path, write_stub_notebook):
    from robustemg.orchestration.notebook_html import notebook_to_html

    nb = write_stub_notebook(tmp_path / "n.ipynb", "print('hello from the cell')")
    page = notebook_to_html(nb, tmp_path / "n.html").read_text()
    assert page.lstrip().lower().startswith("<!doctype html") and "hello from the cell" in page


def test_notebook_html_hides_the_code_of_plumbing_cells_and_keeps_their_output(tmp_path):
    import nbformat

    from robustemg.orchestration.notebook_html import notebook_to_html

    nb = nbformat.v4.new_notebook()
    plumbing = nbformat.v4.new_code_cell("opened_the_run = open_it()", metadata={"tags": ["plumbing"]})
    plumbing.outputs = [nbformat.v4.new_output("stream", name="stdout", text="MLflow run abc\n")]
    shown = nbformat.v4.new_code_cell("sections.paper_tables(summary)")
    nb.cells = [nbformat.v4.new_code_cell("params_file = 'x'", metadata={"tags": ["parameters"]}), plumbing, shown]
    path = tmp_path / "n.ipynb"
    nbformat.write(nb, path)
    page = notebook_to_html(path, tmp_path / "n.html").read_text()
    assert "MLflow run abc" in page and "paper_tables" in page
    assert "opened_the_run" not in page and "params_file" not in page


# --------------------------------------------------------------------------- items 1 and 5 with real kernels

_FAIL_BODY = 'raise RuntimeError(f"/data/s{subject}.mat: file not found")\n'
_OK_BODY = '''import pandas as pd
from robustemg.experiment.tracking import RunLogger
logger = RunLogger.open(tracking_uri=tracking_uri, run_id=run_id)
logger.log_dataframe(pd.DataFrame({"rate": [0.0], "mask": [0], "accuracy": [0.5], "n_windows": [1]}),
                     "results/per_mask.csv")
'''


@pytest.mark.slow
def test_grid_stops_after_identical_failures_and_a_finished_rerun_adds_no_parent(
    tmp_path, smoke_grid_file, write_stub_notebook, sqlite_store
):
    from robustemg.experiment.tracking import make_client
    from robustemg.orchestration.local import run_grid

    uri = sqlite_store(tmp_path / "mlflow.db")
    failing = write_stub_notebook(tmp_path / "fail.ipynb", _FAIL_BODY)
    grid = load_grid(smoke_grid_file(tmp_path / "a", notebook=failing))  # 4 keys
    report = run_grid(grid, tracking_uri=uri, output_root=tmp_path / "out", progress=False, stop_after=2)
    assert [o.status for o in report.outcomes] == ["FAILED", "FAILED"]
    assert report.stopped and "first 2 runs" in report.stopped

    ok = write_stub_notebook(tmp_path / "ok.ipynb", _OK_BODY)
    grid = load_grid(smoke_grid_file(tmp_path / "b", notebook=ok), only={"model": ["cnn3d"]})
    first = run_grid(grid, tracking_uri=uri, output_root=tmp_path / "out", progress=False)
    assert [o.status for o in first.outcomes] == ["FINISHED", "FINISHED"]
    again = run_grid(grid, tracking_uri=uri, output_root=tmp_path / "out", progress=False)
    assert again.parent_run_id is None and {o.status for o in again.outcomes} == {"SKIPPED"}
    client = make_client(uri)
    experiment = client.get_experiment_by_name(grid.name)
    parents = client.search_runs([experiment.experiment_id], "tags.kind = 'grid'")
    assert len(parents) == 2  # the stopped grid and the first full one; the rerun added none
