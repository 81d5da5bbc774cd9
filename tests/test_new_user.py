"""What a new user sees (issue 30): the UI's saved views and links, the port check, notebook
overrides from papermill, the grid's status line, interrupt and "nothing to do" messages, the
summary notebook's run and metadata, the notebook HTML, the quiet kernel spec."""

from __future__ import annotations

import http.server
import json
import socket
import threading

import pandas as pd
import pytest

from robustemg.cli import main
from robustemg.core.paths import repo_root
from robustemg.experiment.config import ConfigError, load_grid

SMOKE = repo_root() / "params" / "smoke.yaml"


# --------------------------------------------------------------------------- item 6: the UI's saved views


def _view(client, experiment_id, view_id):
    from robustemg.experiment.tracking import SAVED_VIEW_PREFIX

    envelope = json.loads(client.get_experiment(experiment_id).tags[SAVED_VIEW_PREFIX + view_id])
    return envelope, json.loads(envelope["state"])


def test_a_new_experiment_has_the_accuracy_view_the_link_opens(tmp_path, sqlite_store):
    from robustemg.experiment.tracking import (
        ACCURACY_VIEW,
        get_or_create_experiment,
        make_client,
        runs_table_url,
    )

    uri = sqlite_store(tmp_path / "mlflow.db")
    experiment_id = get_or_create_experiment("smoke", uri)
    envelope, state = _view(make_client(uri), experiment_id, ACCURACY_VIEW)
    # MLflow 3.18's saved-view envelope: a string name, a number createdAt and the state as a JSON string.
    assert envelope["name"] == "accuracy by run" and isinstance(envelope["createdAt"], int)
    assert isinstance(envelope["state"], str)
    assert state["searchFilter"] == "tags.kind = 'run'"
    assert state["selectedColumns"][:5] == [f"metrics.`acc_{r}`" for r in (0, 10, 25, 50, 75)]
    # a width applies only to a column in columnOrder: the run names are not cut
    assert state["columnOrder"] == ["attributes.`Run Name`"] and state["columnWidths"]["attributes.`Run Name`"] >= 240
    assert f"viewStateShareKey={ACCURACY_VIEW}&" in runs_table_url(uri, experiment_id)


def test_the_accuracy_view_follows_the_grids_rates_and_is_rewritten_only_when_it_changes(tmp_path, sqlite_store):
    from robustemg.experiment.run import rate_metric_name
    from robustemg.experiment.tracking import (
        ACCURACY_VIEW,
        get_or_create_experiment,
        make_client,
        set_accuracy_view,
    )

    uri = sqlite_store(tmp_path / "mlflow.db")
    client = make_client(uri)
    experiment_id = get_or_create_experiment("g", uri)
    set_accuracy_view(client, experiment_id, [0.0, 0.5])
    first, state = _view(client, experiment_id, ACCURACY_VIEW)
    assert state["selectedColumns"][:2] == [f"metrics.`{rate_metric_name(r)}`" for r in (0.0, 0.5)]
    set_accuracy_view(client, experiment_id, [0.0, 0.5])
    assert _view(client, experiment_id, ACCURACY_VIEW)[0] == first  # unchanged: not rewritten
    set_accuracy_view(client, experiment_id)  # no rates: an existing view is kept
    assert _view(client, experiment_id, ACCURACY_VIEW)[1] == state


def test_log_headline_logs_the_summary_metrics_and_the_summary_view(tmp_path, sqlite_store):
    from robustemg.experiment.tracking import (
        SUMMARY_VIEW,
        RunLogger,
        get_or_create_experiment,
        make_client,
    )
    from robustemg.orchestration.summary import log_headline

    uri = sqlite_store(tmp_path / "mlflow.db")
    grid = load_grid(SMOKE)
    rows = [(m, a, 1, r, k, 0.9 - r / 2 + 0.01 * k, 10) for m in ("cnn3d", "capsnet3d") for a in ("0", "combined")
            for r in (0.0, 0.5) for k in range(3)]
    per_mask = pd.DataFrame(rows, columns=["model", "augmentation", "subject", "rate", "mask", "accuracy", "n_windows"])
    logger = RunLogger.open(tracking_uri=uri, experiment_name=grid.name)
    text = log_headline(logger, grid, per_mask)
    metrics = make_client(uri).get_run(logger.run_id).data.metrics
    assert metrics["acc_cnn3d_augcombined_50"] == pytest.approx(0.9 - 0.25 + 0.01)
    assert len(metrics) == 2 * 2 * 2
    assert "| CapsNet3D | Combined | 0.910 | 0.660 ns |" in text
    _, state = _view(make_client(uri), get_or_create_experiment(grid.name, uri), SUMMARY_VIEW)
    assert state["searchFilter"] == "tags.kind = 'summary'"
    assert sorted(state["selectedColumns"]) == sorted(f"metrics.`{m}`" for m in metrics if "_augcombined_" in m)


# --------------------------------------------------------------------------- item 5: a second `ui`


class _Handler(http.server.BaseHTTPRequestHandler):
    answers: dict = {}

    def do_GET(self):  # noqa: N802 (http.server's name)
        body = self.answers.get(self.path.split("?")[0])
        self.send_response(200 if body is not None else 404)
        self.end_headers()
        self.wfile.write((body or "").encode())

    def log_message(self, *args):
        pass


@pytest.fixture
def fake_server():
    servers = []

    def start(answers):
        handler = type("H", (_Handler,), {"answers": answers})
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return server.server_address[1]

    yield start
    for server in servers:
        server.shutdown()


def test_ui_on_a_port_our_ui_holds_prints_its_links_and_exits_0(tmp_path, sqlite_store, fake_server, capsys):
    from robustemg.experiment.tracking import get_or_create_experiment
    from robustemg.orchestration.ui import existing_ui

    uri = sqlite_store(tmp_path / "mlflow.db")
    get_or_create_experiment("smoke", uri)
    from robustemg.experiment.tracking import make_client

    experiments = [{"experiment_id": e.experiment_id, "name": e.name, "creation_time": e.creation_time}
                   for e in make_client(uri).search_experiments()]
    port = fake_server({"/health": "OK", "/ajax-api/2.0/mlflow/experiments/search": json.dumps({"experiments": experiments})})
    assert existing_ui(f"http://127.0.0.1:{port}", uri) == "ours"
    other_store = sqlite_store(tmp_path / "other" / "mlflow.db")  # same ids and names, made at another time
    get_or_create_experiment("smoke", other_store)
    assert existing_ui(f"http://127.0.0.1:{port}", other_store) == "mlflow"
    assert main(["ui", "--tracking-uri", uri, "--port", str(port)]) == 0
    out = capsys.readouterr().out
    assert f"already up on http://127.0.0.1:{port}" in out
    assert f"smoke: http://127.0.0.1:{port}/#/experiments/" in out and "viewStateShareKey=accuracy" in out


def test_ui_on_a_port_something_else_holds_says_so_and_offers_port(tmp_path, sqlite_store, fake_server, capsys):
    uri = sqlite_store(tmp_path / "mlflow.db")
    other = fake_server({"/": "hello"})
    assert main(["ui", "--tracking-uri", uri, "--port", str(other)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an MLflow UI" in err[0] and f"--port {other + 1}" in err[0]
    mlflow_elsewhere = fake_server({"/health": "OK", "/ajax-api/2.0/mlflow/experiments/search": '{"experiments": []}'})
    assert main(["ui", "--tracking-uri", uri, "--port", str(mlflow_elsewhere)]) == 1
    assert "another MLflow UI" in capsys.readouterr().err


def test_port_in_use():
    from robustemg.orchestration.ui import port_in_use

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert port_in_use("127.0.0.1", port)
    assert not port_in_use("127.0.0.1", port)


def test_mlflow_ui_noise_is_filtered_and_the_rest_kept():
    from robustemg.orchestration.ui import is_noise

    noise = [
        "Registry store URI not provided. Using backend store URI.",
        "[MLflow] Security middleware enabled with default settings (localhost-only). To allow ...",
        "/x/mlflow/server/fastapi_app.py:24: StarletteDeprecationWarning: starlette.middleware.wsgi is deprecated",
        "  from starlette.middleware.wsgi import WSGIMiddleware",
        '2026/12/22 00:29:16 INFO:     127.0.0.1:41246 - "GET /static-files/x.js HTTP/1.1" 200 OK',
    ]
    assert all(is_noise(line) for line in noise)
    assert not is_noise("ERROR:    [Errno 98] error while attempting to bind on address: address already in use")
    assert not is_noise("Traceback (most recent call last):")


# --------------------------------------------------------------------------- item 2: papermill -p overrides


def test_overrides_from_papermill_strings_and_yaml():
    from robustemg.orchestration.notebook_run import parse_overrides

    assert parse_overrides('{"train.epochs": 1}') == {"train.epochs": 1}
    assert parse_overrides("{train.epochs: 1, train.lr: 0.01}") == {"train.epochs": 1, "train.lr": 0.01}
    assert parse_overrides({"train.epochs": 2}) == {"train.epochs": 2}
    assert parse_overrides(None) == {} == parse_overrides("") == parse_overrides("{}")
    for bad in ("[1, 2]", "3", 3, "{unclosed", ["train.epochs"]):
        with pytest.raises(ConfigError) as info:
            parse_overrides(bad)
        assert "\n" not in str(info.value) and "expected a mapping" in str(info.value)


def test_open_notebook_run_takes_a_string_override(tmp_path, sqlite_store):
    from robustemg.orchestration.notebook_run import open_notebook_run

    uri = sqlite_store(tmp_path / "mlflow.db")
    nbrun = open_notebook_run(str(SMOKE), model="cnn3d", augmentation="0", subject=1,
                              overrides='{"train.epochs": 1}', tracking_uri=uri, output_dir=str(tmp_path / "o"),
                              watch=False)
    assert nbrun.config["train"]["epochs"] == 1
    nbrun.logger.close("KILLED")


# --------------------------------------------------------------------------- item 7: the grid's status line


def test_notebook_stage_is_the_heading_above_the_running_cell(tmp_path):
    from robustemg.orchestration.progress import notebook_stage, stage_text

    def cell(kind, source, status=None):
        meta = {"papermill": {"status": status}} if status else {}
        return {"cell_type": kind, "source": source, "metadata": meta}

    path = tmp_path / "n.ipynb"
    cells = [cell("markdown", "# Title"), cell("code", "x", "completed"), cell("markdown", "## Training\ntext"),
             cell("code", "train()", "running"), cell("markdown", "## Dropout protocol"), cell("code", "y", "pending")]
    path.write_text(json.dumps({"cells": cells}))
    assert notebook_stage(path) == "Training"
    cells[1]["metadata"]["papermill"]["status"] = "running"
    cells[3]["metadata"]["papermill"]["status"] = "pending"
    path.write_text(json.dumps({"cells": cells}))
    assert notebook_stage(path) == "starting"
    assert notebook_stage(tmp_path / "absent.ipynb") is None
    (tmp_path / "half.ipynb").write_text('{"cells": [')
    assert notebook_stage(tmp_path / "half.ipynb") is None
    assert stage_text("Training", 3, 20) == "Training, epoch 3/20"
    assert stage_text("Dropout protocol", 3, 20) == "Dropout protocol"


def test_stage_watcher_reports_the_epoch_from_the_runs_metric(tmp_path, sqlite_store):
    from robustemg.experiment.tracking import RunLogger
    from robustemg.orchestration.progress import StageWatcher

    uri = sqlite_store(tmp_path / "mlflow.db")
    logger = RunLogger.open(tracking_uri=uri, experiment_name="g")
    path = tmp_path / "n.ipynb"
    path.write_text(json.dumps({"cells": [{"cell_type": "markdown", "source": ["## Training"], "metadata": {}},
                                          {"cell_type": "code", "source": "", "metadata": {"papermill": {"status": "running"}}}]}))
    seen = []
    watcher = StageWatcher(path, logger.client, logger.run_id, seen.append, epochs=4)
    assert watcher.poll() == "Training"
    for epoch in (1, 2):
        logger.log_metrics({"train_loss": 1.0 / epoch}, step=epoch)
    assert watcher.poll() == "Training, epoch 2/4"
    assert watcher.poll() == "Training, epoch 2/4" and seen == ["Training", "Training, epoch 2/4"]  # once per change
    logger.close()


# --------------------------------------------------------------------------- items 9 and 11: messages


def _fake_report(uri, **fields):
    from robustemg.orchestration.runs import GridReport

    report = GridReport(grid_name="smoke", tracking_uri=uri, plan=[], **fields)
    return report


def test_interrupt_before_any_run_does_not_claim_a_killed_run(tmp_path, sqlite_store, monkeypatch, capsys):
    import robustemg.orchestration.local as local

    uri = sqlite_store(tmp_path / "mlflow.db")
    monkeypatch.setattr(local, "run_grid", lambda grid, **kw: _fake_report(uri, interrupted=True, parent_run_id="p"))
    assert main(["grid", str(SMOKE), "--tracking-uri", uri]) == 130
    err = capsys.readouterr().err
    assert "no run had started" in err and "KILLED" not in err


def test_interrupt_names_the_killed_run(tmp_path, sqlite_store, monkeypatch, capsys):
    import robustemg.orchestration.local as local
    from robustemg.experiment.config import RunKey
    from robustemg.orchestration.runs import RunOutcome

    uri = sqlite_store(tmp_path / "mlflow.db")
    killed = RunOutcome(RunKey("cnn3d", "0", 1), "KILLED", "a" * 32)
    monkeypatch.setattr(local, "run_grid",
                        lambda grid, **kw: _fake_report(uri, interrupted=True, parent_run_id="p", outcomes=[killed]))
    assert main(["grid", str(SMOKE), "--tracking-uri", uri]) == 130
    assert f"run cnn3d-aug0-s1 ({'a' * 32}) is marked KILLED" in capsys.readouterr().err


def test_finished_phrase_counts_and_says_selected():
    from robustemg.cli.grid import _finished_phrase

    assert _finished_phrase(1, True) == "the 1 selected run is"
    assert _finished_phrase(1, False) == "the 1 run is"
    assert _finished_phrase(4, True) == "all 4 selected runs are"


def test_faults_names_its_own_flag_for_an_unknown_run(tmp_path, sqlite_store, capsys):
    uri = sqlite_store(tmp_path / "mlflow.db")
    assert main(["faults", "--run-id", "d" * 32, "--tracking-uri", uri]) == 2
    err = capsys.readouterr().err
    assert f"--run-id {'d' * 32}: no such run" in err


def test_notebook_html_loads_nothing_from_a_cdn(tmp_path, write_stub_notebook):
    import re

    from robustemg.orchestration.notebook_html import notebook_to_html

    nb = write_stub_notebook(tmp_path / "n.ipynb", "print('hello')")
    page = notebook_to_html(nb, tmp_path / "n.html").read_text()
    assert "hello" in page and "<style" in page
    assert re.findall(r"<script[^>]*\bsrc=", page) == []
    assert not re.search(r"https?://[^\"' ]*(jquery|require|mermaid|mathjax)", page, re.I)


def test_quiet_kernel_spec_adds_the_flag_once(tmp_path):
    from robustemg.orchestration.kernel import QUIET_FLAG, quiet_kernel_spec

    (tmp_path / "kernel.json").write_text(json.dumps({"argv": ["/x/python", "-m", "ipykernel_launcher", "-f",
                                                               "{connection_file}"], "language": "python"}))
    assert quiet_kernel_spec(tmp_path)
    assert not quiet_kernel_spec(tmp_path)
    assert json.loads((tmp_path / "kernel.json").read_text())["argv"].count(QUIET_FLAG) == 1
    (tmp_path / "kernel.json").write_text(json.dumps({"argv": ["R", "--slave"], "language": "R"}))
    assert not quiet_kernel_spec(tmp_path)


# --------------------------------------------------------------------------- item 10: the summary notebook


def test_summary_notebook_run_by_hand_gets_the_clis_name_tags_and_folder(tmp_path, sqlite_store):
    from robustemg.experiment.tracking import make_client
    from robustemg.orchestration.runs import output_root_path
    from robustemg.orchestration.summary import open_summary_run, summary_output_dir

    uri = sqlite_store(tmp_path / "mlflow.db")
    grid = load_grid(SMOKE)
    logger, out = open_summary_run(grid, tracking_uri=uri)
    try:
        run = make_client(uri).get_run(logger.run_id)
        assert run.info.run_name.startswith("summary 20") and logger.owns_run
        assert run.data.tags["kind"] == "summary" and run.data.tags["grid"] == "smoke"
        assert run.data.tags["launcher"] in ("jupyter", "papermill")
        assert out == summary_output_dir(grid, logger.run_id) == output_root_path(None) / "smoke" / f"summary-{logger.run_id[:8]}"
        assert out.is_dir()
    finally:
        logger.close()
        out.rmdir()


def test_summary_notebook_opens_clean_in_jupyterlab():
    """No change JupyterLab would make on opening it: ids, nbformat 4.5, the kernel's language_info."""
    import nbformat
    from ipykernel.ipkernel import IPythonKernel

    path = repo_root() / "notebooks" / "summary.ipynb"
    raw = json.loads(path.read_text())
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert (raw["nbformat"], raw["nbformat_minor"]) == (4, nbformat.v4.nbformat_minor)
    assert all(c.get("id") for c in raw["cells"])
    assert all(c["outputs"] == [] and c["execution_count"] is None for c in raw["cells"] if c["cell_type"] == "code")
    theirs = dict(IPythonKernel.language_info)
    ours = dict(raw["metadata"]["language_info"])
    assert ours.pop("version").split(".")[:2] == theirs.pop("version").split(".")[:2]
    assert ours == theirs
    source = "".join("".join(c["source"]) for c in raw["cells"])
    # open_summary opens the summary run as the CLI names and tags it (open_summary_run)
    assert "open_summary(" in source and "tempfile" not in source and "log_headline(" in source


def test_an_interrupt_kills_the_notebooks_kernel_before_raising(tmp_path):
    """Ctrl-C during a notebook: its kernel (found by its connection folder) is killed, then KeyboardInterrupt."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from robustemg.orchestration.notebook import _kill_kernels_on_signal

    folder = str(tmp_path / "robustemg-kernel-test")
    kernel = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", folder])
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", str(tmp_path / "elsewhere")])
    try:
        with pytest.raises(KeyboardInterrupt), _kill_kernels_on_signal(folder):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)  # the handler runs here
        assert kernel.wait(timeout=10) == -signal.SIGKILL
        assert other.poll() is None  # not this notebook's
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    finally:
        for p in (kernel, other):
            p.kill()
            p.wait()


def test_asyncio_report_of_a_killed_kernels_task_is_dropped_and_others_kept():
    import logging

    from nbclient.exceptions import DeadKernelError

    from robustemg.orchestration.notebook import _keep_record

    def record(exc, msg="Task exception was never retrieved"):
        return logging.LogRecord("asyncio", logging.ERROR, "x", 1, msg, None, (type(exc), exc, None))

    assert not _keep_record(record(DeadKernelError("Kernel died")))
    assert _keep_record(record(RuntimeError("other")))
    assert _keep_record(record(DeadKernelError("Kernel died"), "something else"))
