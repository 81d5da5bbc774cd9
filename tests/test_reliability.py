"""Issue 31, "nothing lost, again": each probe's reproduction, refused or survived in one line.

Hostile grid files (an alias bomb, binary or UTF-16 text, a 20,000-deep list, a symlink
loop), bad values that used to fail once per run, non-integer subjects from papermill,
a store that fills up or is corrupt, a leaked database password, two drivers on one
tracking server, and the kernel folders and notebook outcomes of item 10.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from robustemg.core.paths import repo_root
from robustemg.experiment.config import ConfigError, load_grid, load_run_config

SMOKE = repo_root() / "params" / "smoke.yaml"


def smoke_with(tmp_path: Path, file_name: str = "g.yaml", **sections) -> Path:
    """The smoke grid with ``sections`` merged in (a section's keys replace the smoke ones)."""
    raw = yaml.safe_load(SMOKE.read_text())
    for section, values in sections.items():
        if isinstance(values, dict) and isinstance(raw.get(section), dict):
            raw[section] = {**raw[section], **values}
        else:
            raw[section] = values
    path = tmp_path / file_name
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def one_line_refusal(path: Path, *pattern: str) -> str:
    """load_grid refuses ``path`` with a one-line ConfigError naming the file and each pattern."""
    with pytest.raises(ConfigError) as info:
        load_grid(path)
    message = str(info.value)
    assert "\n" not in message and str(path.name) in message, message
    for p in pattern:
        assert re.search(p, message), (p, message)
    return message


# --------------------------------------------------------------------------- 3. alias bomb


def bomb(levels: int, fan: int = 9) -> str:
    """``levels`` of ``fan`` aliases each: fan**levels strings once loaded (9**9 = 387 M)."""
    lines = ["  l0: &l0 [" + ", ".join(['"lol"'] * fan) + "]"]
    lines += [f"  l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * fan) + "]" for i in range(1, levels)]
    return "name: bomb\ndescription:\n" + "\n".join(lines) + "\ngrid: {model: [cnn3d], augmentation: ['0'], subject: [1]}\n"


def test_yaml_alias_bomb_is_refused_before_it_is_built(tmp_path):
    import time
    import tracemalloc

    path = tmp_path / "bomb.yaml"
    path.write_text(bomb(9))
    tracemalloc.start()
    start = time.perf_counter()
    one_line_refusal(path, r"more than 100,000 values", r"aliases")
    elapsed = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # Before: 55 s and > 4 GB, then MemoryError. The bound is checked on the parser's events.
    assert elapsed < 5 and peak < 50 * 2**20, (elapsed, peak)
    # Aliases within the bound are ordinary YAML and still work.
    small = tmp_path / "small.yaml"
    small.write_text(SMOKE.read_text().replace("  cnn3d: {width: 0.125}", "  cnn3d: &w {width: 0.125}")
                     .replace("  capsnet3d: {width: 0.0625}", "  capsnet3d: *w"))
    assert load_grid(small).settings["model_options"]["capsnet3d"] == {"width": 0.125}


# --------------------------------------------------------------------------- 7. unreadable files


def test_binary_utf16_deep_and_looping_grid_files_fail_in_one_line(tmp_path):
    utf16 = tmp_path / "utf16.yaml"
    utf16.write_bytes(SMOKE.read_text().encode("utf-16"))
    one_line_refusal(utf16, "not UTF-8 text", "UTF-16", "save the grid file as UTF-8")
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(bytes(range(256)) * 4)
    one_line_refusal(binary, "not UTF-8 text")
    deep = tmp_path / "deep.yaml"
    deep.write_text("name: deep\ndescription: " + "[" * 20_000 + "]" * 20_000 + "\n")
    one_line_refusal(deep, "nested more than 64 levels")
    (tmp_path / "loop-a.yaml").symlink_to(tmp_path / "loop-b.yaml")
    (tmp_path / "loop-b.yaml").symlink_to(tmp_path / "loop-a.yaml")
    with pytest.raises(ConfigError, match="loop-a.yaml") as info:
        load_grid(tmp_path / "loop-a.yaml")
    assert "\n" not in str(info.value)
    # The CLI prints each as one error line (exit 2), no traceback.
    import subprocess
    import sys

    for path in (utf16, binary, deep, tmp_path / "loop-a.yaml"):
        done = subprocess.run([sys.executable, "-m", "robustemg", "grid", str(path), "--dry-run"],
                              capture_output=True, text=True, timeout=120,
                              env={**__import__("os").environ, "PYTHONPATH": str(repo_root() / "src")})
        assert done.returncode == 2, done.stderr
        assert done.stderr.count("\n") == 1 and done.stderr.startswith("robustemg grid: error:"), done.stderr


# --------------------------------------------------------------------------- 4. subjects from papermill


@pytest.mark.parametrize("subject", [1.7, -1, 0, "1.5", True, None])
def test_non_integer_or_negative_subjects_are_refused_naming_subject(subject):
    with pytest.raises(ConfigError, match=r"'subject' = .*expected an integer >= 1") as info:
        load_run_config(SMOKE, model="cnn3d", augmentation="0", subject=subject)
    assert "\n" not in str(info.value)


def test_integer_subjects_in_any_spelling_are_accepted():
    import numpy as np

    for subject in (2, "2", np.int64(2)):
        assert load_run_config(SMOKE, model="cnn3d", augmentation="0", subject=subject)["subject"] == 2


def test_notebook_parameters_are_validated_like_the_cli(tmp_path):
    """The run notebook's opening (what papermill's -p reaches) refuses what the CLI refuses."""
    from robustemg.orchestration.notebook_run import open_notebook_run

    with pytest.raises(ConfigError, match="'subject' = 1.7"):
        open_notebook_run(str(SMOKE), model="cnn3d", augmentation="0", subject=1.7, watch=False)
    with pytest.raises(ConfigError, match="'train.seed' = -1"):
        open_notebook_run(str(SMOKE), model="cnn3d", augmentation="0", subject=1,
                          overrides={"train.seed": -1}, watch=False)


# --------------------------------------------------------------------------- 8. values failing every run


BAD_VALUES = [
    ({"train": {"seed": -1}}, r"'train\.seed' = -1: expected an integer in 0\.\.4,294,967,295"),
    ({"train": {"seed": 2**70}}, r"'train\.seed' = 1180591620717411303424: expected an integer in 0\.\."),
    ({"augment": {"mask_seed": -5}}, r"'augment\.mask_seed' = -5: expected an integer in 0\.\."),
    ({"model_options": {"cnn3d": {"width": -1}}}, r"'model_options\.cnn3d\.width' = -1: expected a number in \(0, 16\]"),
    ({"model_options": {"cnn3d": {"width": 0}}}, r"'model_options\.cnn3d\.width' = 0: expected a number in \(0, 16\]"),
    ({"model_options": {"cnn3d": {"width": "wide"}}}, r"'model_options\.cnn3d\.width' = 'wide': expected a number"),
    ({"data": {"synthetic": {"n_gestures": 4.5}}}, r"'data\.synthetic\.n_gestures' = 4\.5: expected an integer"),
    ({"preprocess": {"order": 1000}}, r"'preprocess\.order' = 1000: expected an integer in 1\.\.20"),
    ({"preprocess": {"low_hz": 1e-6}}, r"'preprocess\.low_hz' = 1e-06: expected a number in \[0\.1, inf\) Hz"),
    ({"data": {"context_s": 1e6}}, r"'data\.context_s' = 1000000\.0: expected a number in \[0, 10\] s"),
    ({"train": {"num_threads": 100_000}}, r"'train\.num_threads' = 100000: expected an integer in 1\.\.256"),
    ({"preprocess": {"train_repetitions": [1, 1, 3]}}, r"'preprocess\.train_repetitions' = \[1, 1, 3\]: lists 1 more than once"),
    ({"train": {"lr": 1e300}}, r"'train\.lr' = 1e\+300: expected a number in \(0, 1\]"),
    ({"grid": {"model": ["cnn3d", "lda"], "augmentation": ["0", "online"], "subject": [1]}},
     r"model 'lda' with augmentation 'online' \(1 runs: lda-augonline-s1\) cannot run"),
    ({"name": "x" * 300}, r"'name' is 300 characters: expected at most 100"),
]


@pytest.mark.parametrize(("sections", "pattern"), BAD_VALUES, ids=[p[:40] for _, p in BAD_VALUES])
def test_bad_values_are_refused_before_the_first_run_naming_key_and_range(tmp_path, sections, pattern):
    one_line_refusal(smoke_with(tmp_path, **sections), pattern)


def test_bad_values_in_per_model_and_overrides_are_refused_too(tmp_path):
    path = smoke_with(tmp_path, per_model={"capsnet3d": {"train": {"seed": -3}}})
    one_line_refusal(path, r"'train\.seed' = -3")
    with pytest.raises(ConfigError, match=r"'preprocess\.order' = 50"):
        load_run_config(SMOKE, model="cnn3d", augmentation="0", subject=1, overrides={"preprocess.order": 50})
    # The values at the ends of each range are accepted.
    edges = smoke_with(tmp_path, "edges.yaml",  train={"seed": 2**32 - 1, "lr": 1.0, "num_threads": 1},
                       augment={"mask_seed": 0}, preprocess={"order": 20, "low_hz": 0.1},
                       data={"context_s": 0.0})
    assert load_grid(edges).settings["train"]["seed"] == 2**32 - 1


# --------------------------------------------------------------------------- 2. a full store


def test_full_store_during_a_sequential_grid_stops_in_one_line_with_the_outcome_table(
    tmp_path, monkeypatch, capsys, smoke_grid_file, write_stub_notebook, sqlite_store
):
    """The claim file of the second key cannot be written (ENOSPC): one line, the table, exit 2."""
    import errno
    import os
    import time

    from robustemg.cli import main
    from robustemg.experiment.tracking import make_client, search_all_runs
    from robustemg.orchestration import claims as claims_mod
    from robustemg.orchestration import runs as runs_mod

    store = sqlite_store(tmp_path / "store" / "mlflow.db")
    notebook = write_stub_notebook(tmp_path / "nb.ipynb", "x = 1\n")
    grid_file = smoke_grid_file(tmp_path, name="t-enospc", notebook=notebook)
    def logs_its_result(notebook, output, parameters, **kwargs):
        import pandas as pd

        from robustemg.experiment.tracking import RunLogger

        logger = RunLogger.open(tracking_uri=parameters["tracking_uri"], run_id=parameters["run_id"])
        logger.log_dataframe(pd.DataFrame({"rate": [0.0], "mask": [0], "accuracy": [0.5], "n_windows": [4]}),
                             "results/per_mask.csv")

    monkeypatch.setattr(runs_mod, "execute_notebook", logs_its_result)
    real_write, writes = os.write, []

    def write(fd, data):
        if "/claims/" in os.readlink(f"/proc/self/fd/{fd}"):
            writes.append(fd)
            if len(writes) >= 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(claims_mod.os, "write", write)
    start = time.monotonic()
    status = main(["grid", str(grid_file), "--tracking-uri", store, "--output-dir", str(tmp_path / "out"),
                   "--no-progress"])
    elapsed = time.monotonic() - start
    out, err = capsys.readouterr()
    assert status == 2 and elapsed < 60, (status, elapsed, err)
    errors = [line for line in err.splitlines() if line.startswith("robustemg grid: error:")]
    assert len(errors) == 1 and "No space left on device" in errors[0] and "claim cnn3d-augcombined-s1" in errors[0]
    assert "Traceback" not in err
    assert re.search(r"cnn3d-aug0-s1\s+FINISHED", out), out  # the outcome table of the runs done
    client = make_client(store)
    experiment = client.get_experiment_by_name("t-enospc")
    statuses = {r.data.tags["kind"]: r.info.status for r in search_all_runs(client, [experiment.experiment_id], "")}
    assert statuses == {"grid": "FAILED", "run": "FINISHED"}  # nothing left RUNNING


# --------------------------------------------------------------------------- 5. a database password


def test_mask_credentials_hides_uri_passwords_in_any_text():
    from robustemg.experiment.tracking import mask_credentials, uri_password

    uri = "postgresql://alice:S3cretPW@127.0.0.1:1/db"
    assert mask_credentials(f"backend {uri}; log") == "backend postgresql://alice:***@127.0.0.1:1/db; log"
    assert mask_credentials("mysql://bob:p%40ss@h/db?password=x&sslmode=on") == "mysql://bob:***@h/db?password=***&sslmode=on"
    assert mask_credentials("sqlite:////tmp/a/mlflow.db http://127.0.0.1:5000") == "sqlite:////tmp/a/mlflow.db http://127.0.0.1:5000"
    assert uri_password(uri) == "S3cretPW" and uri_password("sqlite:///x.db") is None
    assert mask_credentials("connect failed for S3cretPW", ["S3cretPW"]) == "connect failed for ***"


@pytest.mark.slow  # starts `mlflow server` (which fails on the unreachable database)
def test_server_password_is_masked_and_kept_off_the_child_command_lines(tmp_path):
    import os
    import subprocess
    import sys

    uri = "postgresql://alice:S3cretPW@127.0.0.1:1/db"
    proc = subprocess.Popen(
        [sys.executable, "-m", "robustemg", "server", "--backend-store-uri", uri, "--port", "0",
         "--startup-timeout-s", "120", "--artifacts-destination", str(tmp_path / "artifacts")],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env={**os.environ, "PYTHONPATH": str(repo_root() / "src")},
    )
    seen: dict[int, list[str]] = {}
    try:
        _watch_command_lines(proc, seen, 240)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
    commands = _new_command_lines(seen, proc.args)
    assert any("mlflow" in c and "server" in c for c in commands), commands  # the guard and mlflow were seen
    assert not [c for c in commands if "S3cretPW" in c], commands
    assert proc.returncode == 1
    assert "S3cretPW" not in out + err and "postgresql://alice:***@127.0.0.1:1/db" in err, err


# --------------------------------------------------------------------------- 9. two drivers on a server


@pytest.fixture(scope="module")
def tracking_server(tmp_path_factory, sqlite_store):
    """An ``mlflow server`` on 127.0.0.1 (a free port) over a temporary SQLite store."""
    from robustemg.orchestration.server import start_server

    folder = tmp_path_factory.mktemp("server")
    server = start_server(sqlite_store(folder / "mlflow.db"), artifacts_destination=folder / "artifacts",
                          log_path=folder / "server.log", startup_timeout_s=180)
    try:
        yield server
    finally:
        server.stop()


@pytest.mark.slow  # starts `mlflow server`
def test_claims_through_a_tracking_server_let_one_driver_hold_a_key(tracking_server):
    import threading

    from robustemg.experiment.config import RunKey
    from robustemg.experiment.tracking import get_or_create_experiment, make_client, search_all_runs
    from robustemg.orchestration.claims import KeyClaims

    uri = tracking_server.url
    experiment = get_or_create_experiment("t-claims", uri)
    key = RunKey("cnn3d", "0", 1)
    first, second = KeyClaims(uri, experiment), KeyClaims(uri, experiment)
    assert first.enabled and second.enabled and first.folder is None  # claim runs, not lock files
    assert first.claim(key, "h1")
    assert not second.claim(key, "h1")  # the later claimant backs off
    assert "claim run" in second.holder(key, "h1")
    assert second.claim(RunKey("cnn3d", "0", 2), "h1")  # other keys are free
    got = []
    waiter = threading.Thread(target=lambda: got.append(second.claim(key, "h1", wait=True)))
    second.POLL_S = 0.2
    waiter.start()
    waiter.join(2.0)
    assert waiter.is_alive() and not got  # waits in line while the first driver holds the key
    first.release(key, "h1")
    waiter.join(30)
    assert got == [True]
    second.close()
    client = make_client(uri)
    # Released claims are ended and deleted: nothing open, nothing in the runs table.
    assert search_all_runs(client, [experiment], "tags.kind = 'claim' and attributes.status = 'RUNNING'") == []
    assert client.search_runs([experiment]) == []


# --------------------------------------------------------------------------- 5. the password: notebooks and the UI

# Records what the kernel was given (the parameter, and whether the environment holds the
# password), stays a few seconds so its command line can be read, and logs its result.
SEEN_BODY = """import json
import os
import time

import pandas as pd

from robustemg.experiment.tracking import RunLogger

with open("seen.json", "w") as f:
    json.dump({"parameter": tracking_uri, "environment": os.environ.get("MLFLOW_TRACKING_URI")}, f)
time.sleep(4)
logger = RunLogger.open(tracking_uri=tracking_uri, run_id=run_id)
logger.log_dataframe(pd.DataFrame({"rate": [0.0], "mask": [0], "accuracy": [0.5], "n_windows": [4]}),
                     "results/per_mask.csv")
"""


def _new_command_lines(seen: dict[int, list[str]], typed: list[str]) -> list[str]:
    """The descendants' command lines, less those equal to the command the test typed.

    A child caught between fork and exec still shows its parent's command line, the one the
    user typed (with the URI, since this test put it there): not a new place for the password.
    """
    return [" ".join(c) for c in seen.values() if c[1:] != list(typed)[1:]]


def _watch_command_lines(proc, seen: dict[int, list[str]], timeout_s: float) -> None:
    """Record the command line of every descendant of ``proc`` until it exits."""
    import time

    import psutil

    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            for child in psutil.Process(proc.pid).children(recursive=True):
                try:
                    seen[child.pid] = child.cmdline()
                except psutil.Error:
                    pass
        except psutil.NoSuchProcess:
            break
        time.sleep(0.05)


@pytest.mark.slow  # a grid run in a kernel against `mlflow server`
def test_a_tracking_uri_password_stays_out_of_the_notebook_and_off_command_lines(
    tmp_path, tracking_server, smoke_grid_file, write_stub_notebook
):
    """``grid --tracking-uri http://alice:PW@host:port`` (requests sends it as basic auth)."""
    import json
    import os
    import subprocess
    import sys

    from robustemg.experiment.tracking import make_client, search_all_runs

    secret = "S3cretPW"
    uri = tracking_server.url.replace("http://", f"http://alice:{secret}@")
    notebook = write_stub_notebook(tmp_path / "nb.ipynb", SEEN_BODY)
    grid_file = smoke_grid_file(tmp_path, name="t-secret-uri", notebook=notebook)
    grid_command = [sys.executable, "-m", "robustemg", "grid", str(grid_file), "--only", "model=cnn3d", "--only",
                    "augmentation=0", "--tracking-uri", uri, "--output-dir", str(tmp_path / "out"), "--no-progress"]
    proc = subprocess.Popen(
        grid_command,
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env={**os.environ, "PYTHONPATH": str(repo_root() / "src")},
    )
    seen: dict[int, list[str]] = {}
    try:
        _watch_command_lines(proc, seen, 400)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
    assert proc.returncode == 0, err
    commands = _new_command_lines(seen, grid_command)
    assert any("ipykernel" in c for c in commands), commands  # the kernel was seen
    assert not [c for c in commands if secret in c], commands
    assert secret not in out + err and f"alice:***@127.0.0.1:{tracking_server.port}" in err + out

    # The kernel got the URI through its environment; the notebook's parameter is None.
    assert json.loads((tmp_path / "seen.json").read_text()) == {"parameter": None, "environment": uri}
    executed = list((tmp_path / "out").rglob("nb.ipynb"))
    assert len(executed) == 1 and secret not in executed[0].read_text()
    assert "tracking_uri = None" in executed[0].read_text()
    client = make_client(tracking_server.url)
    experiment = client.get_experiment_by_name("t-secret-uri")
    (run,) = search_all_runs(client, [experiment.experiment_id], "tags.kind = 'run'")
    assert run.info.status == "FINISHED", run.data.tags.get("error")  # the environment's URI worked
    for name in ("notebook/nb.ipynb", "notebook/nb.html"):
        logged = client.download_artifacts(run.info.run_id, name, str(tmp_path / "dl"))
        assert secret not in Path(logged).read_text(encoding="utf-8"), name
    assert "MLFLOW_TRACKING_URI" not in os.environ or secret not in os.environ["MLFLOW_TRACKING_URI"]


def test_the_kernel_uri_is_shared_by_one_store_and_restored(monkeypatch):
    """Notebooks of one URI share ``$MLFLOW_TRACKING_URI``; the previous value comes back after the last."""
    import os
    import threading

    from robustemg.orchestration.notebook import _credential_free, kernel_tracking_uri

    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///before.db")
    secret = "postgresql://alice:S3cretPW@h/db"
    assert _credential_free({"tracking_uri": secret, "run_id": "r"}) == ({"tracking_uri": None, "run_id": "r"}, secret)
    assert _credential_free({"tracking_uri": "http://h:5000"}) == ({"tracking_uri": "http://h:5000"}, None)
    with kernel_tracking_uri(secret):
        with kernel_tracking_uri(secret):
            assert os.environ["MLFLOW_TRACKING_URI"] == secret
        assert os.environ["MLFLOW_TRACKING_URI"] == secret  # the other notebook still runs
        other = "postgresql://bob:Other@h/db"
        entered = threading.Event()

        def second_store():
            with kernel_tracking_uri(other):
                entered.set()
                assert os.environ["MLFLOW_TRACKING_URI"] == other

        waiter = threading.Thread(target=second_store)
        waiter.start()
        assert not entered.wait(0.3)  # another store's notebook waits: no kernel gets the wrong URI
    waiter.join(10)
    assert entered.is_set() and not waiter.is_alive()
    assert os.environ["MLFLOW_TRACKING_URI"] == "sqlite:///before.db"
    with kernel_tracking_uri(None):
        assert os.environ["MLFLOW_TRACKING_URI"] == "sqlite:///before.db"


@pytest.mark.slow  # starts `mlflow ui` (which fails on the unreachable database)
def test_ui_keeps_the_store_password_off_mlflow_uis_command_line(tmp_path):
    import os
    import subprocess
    import sys

    from robustemg.orchestration.server import free_port

    uri = "postgresql://alice:S3cretPW@127.0.0.1:1/db"
    proc = subprocess.Popen(
        [sys.executable, "-m", "robustemg", "ui", "--tracking-uri", uri, "--port", str(free_port())],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env={**os.environ, "PYTHONPATH": str(repo_root() / "src")},
    )
    seen: dict[int, list[str]] = {}
    try:
        _watch_command_lines(proc, seen, 240)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
    commands = _new_command_lines(seen, proc.args)
    assert any("mlflow" in c and " ui " in f"{c} " for c in commands), commands  # mlflow ui was seen
    assert not [c for c in commands if "S3cretPW" in c], commands
    assert proc.returncode == 1 and "S3cretPW" not in out + err, err


def test_ui_command_carries_no_store_uri_and_its_environment_does():
    from robustemg.orchestration.ui import ui_command, ui_environment

    uri = "postgresql://alice:S3cretPW@127.0.0.1:1/db"
    command = ui_command(uri, None, "127.0.0.1", 5000, 1)
    assert "--backend-store-uri" not in command and not [a for a in command if "S3cretPW" in a]
    assert ui_environment(uri) == {"MLFLOW_BACKEND_STORE_URI": uri, "MLFLOW_REGISTRY_STORE_URI": uri}


# --------------------------------------------------------------------------- 10. no results logged


def test_a_notebook_that_logs_no_results_ends_failed(tmp_path, monkeypatch, smoke_grid_file, write_stub_notebook,
                                                     sqlite_store):
    from robustemg.experiment.tracking import make_client
    from robustemg.orchestration import runs as runs_mod
    from robustemg.orchestration.local import run_grid

    store = sqlite_store(tmp_path / "store" / "mlflow.db")
    grid = load_grid(smoke_grid_file(tmp_path, name="t-no-results",
                                     notebook=write_stub_notebook(tmp_path / "nb.ipynb", "x = 1\n")))
    monkeypatch.setattr(runs_mod, "execute_notebook", lambda *args, **kwargs: None)  # runs, logs nothing
    report = run_grid(grid, tracking_uri=store, output_root=tmp_path / "out", progress=False, stop_after=0)
    assert [o.status for o in report.outcomes] == ["FAILED"] * len(grid.runs)
    assert "no results logged" in report.outcomes[0].error
    run = make_client(store).get_run(report.outcomes[0].run_id)
    assert run.info.status == "FAILED" and run.data.tags["error"].startswith("NoResultsLogged: no results logged")


# --------------------------------------------------------------------------- 6. a corrupt store


@pytest.mark.parametrize("command", ["summary", "runs", "grid"])
def test_a_corrupt_store_is_named_not_a_database_with_how_to_recover(tmp_path, capsys, command):
    from robustemg.cli import main

    db = tmp_path / "store" / "mlflow.db"
    db.parent.mkdir()
    db.write_bytes(b"garbage, not SQLite" * 1000)
    status = main([command, str(SMOKE), "--tracking-uri", f"sqlite:///{db}"])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert status == 2 and len(lines) == 1, err
    assert f"{db} is not a valid SQLite database" in lines[0] and "free space will not help" in lines[0]
    assert f"mv {db} {db}.corrupt" in lines[0] and str(db.parent / "artifacts") in lines[0]
    assert "writable and has free space" not in lines[0]
