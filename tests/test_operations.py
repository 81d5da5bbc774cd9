"""Operating the grid as a job: terminate signals, stale runs, two drivers on one store, store faults.

Every test starts real processes (``python -m robustemg ...`` drivers, an
``mlflow server``, Jupyter kernels), sends real signals and reads the store
afterwards; everything a test started is killed by process group in a
``finally``. The run notebook is a stub (a few MLflow calls, or a sleep), not
a training.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import pytest

from robustemg.core.paths import repo_root
from robustemg.experiment.config import load_grid
from robustemg.experiment.tracking import get_or_create_experiment, make_client, search_all_runs
from robustemg.orchestration.notebook import KERNEL_DIR_PREFIX
from robustemg.orchestration.server import free_port, is_healthy
from robustemg.orchestration.summary import load_grid_results

pytestmark = pytest.mark.slow

# Logs what a run must (a metric, the per-mask CSV); a key listed in sleep.txt sleeps
# first (a run to interrupt), one listed in freeze.txt makes the store read-only
# before it logs (a store that fails mid-grid).
RUN_BODY = '''import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from robustemg.experiment.tracking import RunLogger

key = f"{model}-aug{augmentation}-s{subject}"
if Path("sleep.txt").exists() and key in Path("sleep.txt").read_text().split():
    time.sleep(300)
if Path("freeze.txt").exists() and key in Path("freeze.txt").read_text().split()[1:]:
    subprocess.run([sys.executable, "freeze.py", Path("freeze.txt").read_text().split()[0]], check=True)
if Path("fill.txt").exists() and key in Path("fill.txt").read_text().split()[1:]:
    subprocess.run([sys.executable, "fill.py", Path("fill.txt").read_text().split()[0]], check=True)
logger = RunLogger.open(tracking_uri=tracking_uri, run_id=run_id)
logger.log_metric("acc_0", 0.5)
frame = pd.DataFrame({"rate": [0.0], "mask": [0], "accuracy": [0.5], "n_windows": [4]})
logger.log_dataframe(frame, "results/per_mask.csv")
'''

# Makes a folder and its files read-only: chmod for a normal user; root ignores
# permissions, so the immutable attribute (chattr +i) for root. "thaw" undoes it.
FREEZE_SCRIPT = '''import os
import subprocess
import sys
from pathlib import Path

folder, thaw = Path(sys.argv[1]), len(sys.argv) > 2
paths = [p for p in folder.iterdir() if p.is_file()] + [folder]
if os.geteuid() == 0:
    subprocess.run(["chattr", "-i" if thaw else "+i", *map(str, paths)], check=True)
else:
    for p in paths:
        p.chmod(0o755 if thaw and p.is_dir() else 0o644 if thaw else 0o555 if p.is_dir() else 0o444)
'''


# Fills the file system of a folder (a small tmpfs) to the last byte, and notes when.
FILL_SCRIPT = '''import errno
import sys
import time
from pathlib import Path

chunk = b"\\0" * (1 << 20)
with open(Path(sys.argv[1]) / "filler", "ab", buffering=0) as f:
    try:
        while True:
            f.write(chunk)
    except OSError as err:
        assert err.errno == errno.ENOSPC, err
Path("filled.txt").write_text(str(time.time()))
'''


def env() -> dict[str, str]:
    """This checkout's sources first on the path, for the drivers and their kernels."""
    src = str(repo_root() / "src")
    # Unbuffered: the tests read what a command has printed while it still runs.
    return {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]),
            "PYTHONUNBUFFERED": "1"}


def spawn(args: list[str], cwd: Path, name: str) -> subprocess.Popen:
    """``python -m robustemg ARGS`` in its own process group, output to ``cwd/name.out|err``."""
    return subprocess.Popen(
        [sys.executable, "-m", "robustemg", *args], cwd=cwd, env=env(), start_new_session=True,
        stdout=(cwd / f"{name}.out").open("w"), stderr=(cwd / f"{name}.err").open("w"),
    )


def descendants(proc: subprocess.Popen) -> list[psutil.Process]:
    try:
        return psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def kill_groups(procs: list[subprocess.Popen], extra: list[psutil.Process] = ()) -> None:
    """SIGKILL the process group of every process started here and of their descendants."""
    groups = set()
    for proc in [*(psutil.Process(p.pid) for p in procs if p.poll() is None), *extra]:
        for member in [proc, *descendants_of(proc)]:
            try:
                groups.add(os.getpgid(member.pid))
            except ProcessLookupError:
                pass
    groups.update(p.pid for p in procs)  # each was started as its group's leader
    for group in groups:
        try:
            os.killpg(group, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    for proc in procs:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass


def descendants_of(proc: psutil.Process) -> list[psutil.Process]:
    try:
        return proc.children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def wait_for(condition: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.5):
    """Poll until ``condition()`` is truthy; returns its value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def all_gone(processes: list[psutil.Process]) -> bool:
    alive = []
    for p in processes:
        try:
            if p.status() != psutil.STATUS_ZOMBIE:
                alive.append(p)
        except psutil.NoSuchProcess:
            pass
    return not alive


def port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def kernel_dirs(pid: int) -> list[Path]:
    return list(Path(tempfile.gettempdir()).glob(f"{KERNEL_DIR_PREFIX}{pid}-*"))


def outcome_rows(out: str) -> dict[str, tuple[str, str]]:
    """The outcome table a grid printed: key -> (status, run id)."""
    rows = re.findall(r"^\s*(\S+-aug\S+-s\d+)\s+([A-Z]+\*?)\s+[\d.]+\s+([0-9a-f]{32})\s*$", out, re.MULTILINE)
    return {key: (status, run_id) for key, status, run_id in rows}


def runs_of(uri: str, grid_name: str, kind: str = "run") -> list:
    client = make_client(uri)
    experiment = client.get_experiment_by_name(grid_name)
    if experiment is None:
        return []
    return search_all_runs(client, [experiment.experiment_id], f"tags.kind = '{kind}'")


@pytest.fixture
def stub_grid(tmp_path, smoke_grid_file, write_stub_notebook, sqlite_store):
    """The smoke grid (4 keys) renamed, on the stub notebook, and its store URI."""
    notebook = write_stub_notebook(tmp_path / "train_evaluate.ipynb", RUN_BODY)
    (tmp_path / "freeze.py").write_text(FREEZE_SCRIPT)
    (tmp_path / "fill.py").write_text(FILL_SCRIPT)
    grid_file = smoke_grid_file(tmp_path, name=f"t-ops-{tmp_path.name[-12:]}", notebook=notebook)
    return grid_file, sqlite_store(tmp_path / "store" / "mlflow.db")


def grid_args(grid_file: Path, uri: str, tmp_path: Path) -> list[str]:
    return ["grid", str(grid_file), "--tracking-uri", uri, "--output-dir", str(tmp_path / "outputs"),
            "--no-progress", "--cell-timeout-s", "280"]


# --------------------------------------------------------------------------- 1. signals


def test_server_stops_on_sigterm_and_dies_with_its_starter_on_sigkill(tmp_path, sqlite_store):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    store = sqlite_store(tmp_path / "store" / "mlflow.db")
    command = ["server", "--port", str(port), "--backend-store-uri", store, "--startup-timeout-s", "240"]
    started: list[subprocess.Popen] = []
    family: list[psutil.Process] = []
    try:
        for signum in (signal.SIGTERM, signal.SIGKILL):
            proc = spawn(command, tmp_path, f"server-{signum}")
            started.append(proc)
            out_file = tmp_path / f"server-{signum}.out"
            # The command prints its addresses (the log among them) once the server answers.
            wait_for(lambda p=proc, f=out_file: p.poll() is not None or (is_healthy(url) and "log:" in f.read_text()),
                     240, "the server to answer /health and the command to print its log path")
            assert proc.poll() is None, (tmp_path / f"server-{signum}.err").read_text()
            out = out_file.read_text()
            log = Path(re.search(r"log:\s+(\S+)", out).group(1))
            family[:] = descendants(proc)
            assert len(family) >= 2, "expected the guard and the mlflow server under the command"
            os.kill(proc.pid, signum)
            status = proc.wait(timeout=60)
            assert status == (0 if signum == signal.SIGTERM else -signal.SIGKILL)
            wait_for(lambda: all_gone(family), 30, f"the server's processes to exit after {signum!r}")
            assert not is_healthy(url, timeout_s=1.0)
            assert port_free(port)
            assert not log.exists(), f"the temporary server log {log} was left behind"

        # A port that something else holds is refused at once, not taken for our server.
        with socket.create_server(("127.0.0.1", port)):
            busy = spawn(command, tmp_path, "server-busy")
            started.append(busy)
            assert busy.wait(timeout=60) == 1
        err = (tmp_path / "server-busy.err").read_text()
        assert "already in use" in err and "up in" not in (tmp_path / "server-busy.out").read_text()
    finally:
        kill_groups(started, family)


def test_grid_driver_sigterm_ends_runs_killed_sigkill_leaves_them_to_the_sweep(stub_grid, tmp_path):
    grid_file, uri = stub_grid
    grid = load_grid(grid_file)
    (tmp_path / "sleep.txt").write_text(grid.runs[1].name)  # the second key sleeps
    started: list[subprocess.Popen] = []
    family: list[psutil.Process] = []
    try:
        for signum in (signal.SIGTERM, signal.SIGKILL):
            proc = spawn(grid_args(grid_file, uri, tmp_path), tmp_path, f"grid-{signum}")
            started.append(proc)

            def sleeping(proc=proc):
                runs = [r for r in runs_of(uri, grid.name) if r.info.status == "RUNNING"
                        and r.data.tags.get("driver_pid") == str(proc.pid)
                        and r.data.tags["run_key"] == grid.runs[1].name]
                return runs and kernel_dirs(proc.pid)

            wait_for(sleeping, 240, "the second key's run to be RUNNING")
            family[:] = descendants(proc)  # the kernel
            os.kill(proc.pid, signum)
            status = proc.wait(timeout=120)
            mine = [r for r in runs_of(uri, grid.name) if r.data.tags.get("driver_pid") == str(proc.pid)]
            parent = [r for r in runs_of(uri, grid.name, "grid") if r.data.tags["driver_pid"] == str(proc.pid)]
            if signum == signal.SIGTERM:
                assert status == 128 + signal.SIGTERM
                assert "SIGTERM" in (tmp_path / f"grid-{signum}.err").read_text()
                assert {r.data.tags["run_key"]: r.info.status for r in mine} == {
                    grid.runs[0].name: "FINISHED", grid.runs[1].name: "KILLED"}
                assert parent[0].info.status == "KILLED"
                assert not kernel_dirs(proc.pid)
            else:
                assert status == -signal.SIGKILL
                assert {r.info.status for r in mine} == {"RUNNING"} and parent[0].info.status == "RUNNING"
            wait_for(lambda: all_gone(family), 60, "the kernel to exit with its driver")

        # The explicit sweep ends what the killed driver left, and removes its kernel folder.
        sweep = subprocess.run([sys.executable, "-m", "robustemg", "runs", "--close-stale", "--tracking-uri", uri],
                               env=env(), capture_output=True, text=True, timeout=120)
        assert sweep.returncode == 0, sweep.stderr
        assert "closed 2 stale runs" in sweep.stdout
        killed = started[-1].pid
        for run in [*runs_of(uri, grid.name), *runs_of(uri, grid.name, "grid")]:
            assert run.info.status not in ("RUNNING", "SCHEDULED")
            if run.data.tags.get("driver_pid") == str(killed):
                assert run.info.status == "KILLED" and run.data.tags["stale"] == "true"
                assert f"pid {killed}" in run.data.tags["error"]
        assert not kernel_dirs(killed)
    finally:
        kill_groups(started, family)


def test_workers_grid_on_sigterm_or_sighup_says_one_line_and_leaves_no_kernel_folders(stub_grid, tmp_path):
    """Every key sleeps; once both workers' kernels run, the driver gets the signal (issue 31.10)."""
    grid_file, uri = stub_grid
    grid = load_grid(grid_file)
    (tmp_path / "sleep.txt").write_text(" ".join(k.name for k in grid.runs))
    started: list[subprocess.Popen] = []
    family: list[psutil.Process] = []
    try:
        for signum in (signal.SIGTERM, signal.SIGHUP):
            name = f"workers-{signal.Signals(signum).name}"
            proc = spawn([*grid_args(grid_file, uri, tmp_path), "--workers", "2"], tmp_path, name)
            started.append(proc)

            def two_kernels(proc=proc):
                pids = [p.pid for p in descendants(proc)]
                running = [r for r in runs_of(uri, grid.name) if r.info.status == "RUNNING"
                           and r.data.tags.get("driver_pid") == str(proc.pid)]
                folders = [d for pid in pids for d in kernel_dirs(pid)]
                return len(running) == 2 and len(folders) == 2 and pids

            wait_for(two_kernels, 400, "both workers' kernels to run")
            time.sleep(2)  # the kernels are in their cells
            family[:] = descendants(proc)  # workers, their kernels, the tracking server
            os.kill(proc.pid, signum)
            assert proc.wait(timeout=180) == 128 + signum
            wait_for(lambda: all_gone(family), 60, "the workers, kernels and server to exit with the driver")
            time.sleep(2)  # anything a dying process still prints lands before we read
            err = (tmp_path / f"{name}.err").read_text()
            lines = [line for line in err.splitlines() if line.strip()]
            assert lines and lines[-1].startswith("robustemg grid: error: terminated by"), err
            assert signal.Signals(signum).name in lines[-1]
            assert not re.search(r"Traceback|DeadKernelError|ZMQError|distributed\.", err), err
            assert len([line for line in lines if "error:" in line]) == 1, err
            leftovers = [d for p in family for d in kernel_dirs(p.pid)]
            assert not leftovers, f"kernel folders (signing keys) left after {signum!r}: {leftovers}"
            mine = [r for r in [*runs_of(uri, grid.name), *runs_of(uri, grid.name, "grid")]
                    if r.data.tags.get("driver_pid") == str(proc.pid)]
            assert len(mine) == 1 + len(grid.runs) and {r.info.status for r in mine} == {"KILLED"}
            assert set(outcome_rows((tmp_path / f"{name}.out").read_text()).values()) == {
                ("KILLED", r.info.run_id) for r in mine if r.data.tags["kind"] == "run"}
    finally:
        kill_groups(started, family)


# --------------------------------------------------------------------------- 2. two drivers


def test_two_drivers_on_one_fresh_store_run_each_key_once(stub_grid, tmp_path):
    grid_file, _ = stub_grid
    uri = f"sqlite:///{tmp_path / 'fresh' / 'mlflow.db'}"  # not made yet: both drivers create it
    grid = load_grid(grid_file)
    drivers = []
    try:
        drivers = [spawn(grid_args(grid_file, uri, tmp_path), tmp_path, f"driver-{i}") for i in (1, 2)]
        statuses = [d.wait(timeout=500) for d in drivers]
        errs = [(tmp_path / f"driver-{i}.err").read_text() for i in (1, 2)]
        assert statuses == [0, 0], errs
        assert not any("Traceback" in e for e in errs), errs
        assert any("claimed by" in e for e in errs), "neither driver said it waited for the other"
        runs = runs_of(uri, grid.name)
        assert sorted(r.data.tags["run_key"] for r in runs) == sorted(k.name for k in grid.runs)
        assert {r.info.status for r in runs} == {"FINISHED"}
        for i in (1, 2):
            out = (tmp_path / f"driver-{i}.out").read_text()
            assert all(k.name in out for k in grid.runs)
    finally:
        kill_groups(drivers)


# --------------------------------------------------------------------------- 3. store faults


@pytest.fixture
def full_store(tmp_path, _empty_store_template):
    """A store on a 32 MiB tmpfs mounted here (root only; skipped where mount is refused), its URI."""
    import shutil

    folder = tmp_path / "tmpfs"
    folder.mkdir()
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(folder)],
                           capture_output=True, text=True)
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs for a full store here: {mount.stderr.strip() or mount.returncode}")
    try:
        (folder / "store").mkdir()
        shutil.copyfile(_empty_store_template, folder / "store" / "mlflow.db")
        yield folder, f"sqlite:///{folder / 'store' / 'mlflow.db'}"
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


@pytest.mark.parametrize("workers", [None, 2], ids=["sequential", "workers-2"])
def test_a_store_filling_up_mid_grid_stops_in_one_line_and_leaves_nothing_open(
    stub_grid, tmp_path, full_store, workers
):
    """The second key's notebook fills the store's tmpfs to the last byte (ENOSPC), a real full disk."""
    grid_file, _ = stub_grid
    folder, uri = full_store
    grid = load_grid(grid_file)
    (tmp_path / "fill.txt").write_text(f"{folder} {grid.runs[1].name}")
    cluster = [] if workers is None else ["--workers", str(workers)]
    started: list[subprocess.Popen] = []
    try:
        proc = spawn([*grid_args(grid_file, uri, tmp_path), *cluster], tmp_path, "full")
        started.append(proc)
        assert proc.wait(timeout=600) == 2
        stopped_after_s = time.time() - float((tmp_path / "filled.txt").read_text())
        err, out = (tmp_path / "full.err").read_text(), (tmp_path / "full.out").read_text()
        assert "Traceback" not in err, err
        errors = [line for line in err.splitlines() if line.startswith("robustemg grid: error:")]
        assert len(errors) == 1 and ("No space left" in errors[0] or "disk is full" in errors[0]), err
        assert "free space" in errors[0]
        print(f"{'sequential' if workers is None else f'--workers {workers}'}: the grid stopped "
              f"{stopped_after_s:.1f} s after the store filled up")
        assert stopped_after_s < 120, f"{stopped_after_s:.0f} s from the full disk to the error line"
        table = outcome_rows(out)
        assert table, out  # the outcome table is printed
        # What the table says agrees with the store; what the store could not end is marked.
        shown = {r.info.run_id: r.info.status for r in [*runs_of(uri, grid.name), *runs_of(uri, grid.name, "grid")]}
        for key, (status, run_id) in table.items():
            if status.endswith("*"):  # the footnote says MLflow still shows it open
                assert shown[run_id] in ("RUNNING", "SCHEDULED"), (key, status, shown[run_id])
            else:
                assert shown[run_id] == status, (key, status, shown[run_id])
        open_runs = [i for i, status in shown.items() if status in ("RUNNING", "SCHEDULED")]
        marked = {run_id for status, run_id in table.values() if status.endswith("*")}
        parent_open = re.search(r"parent run (\w+) \(FAILED; MLflow still shows it RUNNING", out)
        assert set(open_runs) == marked | ({parent_open.group(1)} if parent_open else set()), (open_runs, out)

        # Space freed, the next start closes what the full store left open and completes the grid.
        (folder / "filler").unlink()
        (tmp_path / "fill.txt").unlink()
        proc = spawn([*grid_args(grid_file, uri, tmp_path), *cluster], tmp_path, "after")
        started.append(proc)
        assert proc.wait(timeout=600) == 0, (tmp_path / "after.err").read_text()
        if open_runs:
            assert f"closed {len(open_runs)} stale runs" in (tmp_path / "after.err").read_text()
        everything = [*runs_of(uri, grid.name), *runs_of(uri, grid.name, "grid")]
        assert not [r for r in everything if r.info.status in ("RUNNING", "SCHEDULED")]
        assert load_grid_results(grid, tracking_uri=uri).complete
    finally:
        kill_groups(started)


def test_store_faults_end_in_one_error_line_and_resume_checks_results(stub_grid, tmp_path):
    grid_file, uri = stub_grid
    grid = load_grid(grid_file)
    store = tmp_path / "store"
    freeze = [sys.executable, str(tmp_path / "freeze.py"), str(store)]
    started: list[subprocess.Popen] = []
    try:
        # a. Read-only before the grid.
        get_or_create_experiment("other", uri)  # the store exists
        subprocess.run(freeze, check=True)
        try:
            proc = spawn(grid_args(grid_file, uri, tmp_path), tmp_path, "readonly")
            started.append(proc)
            assert proc.wait(timeout=300) == 2
        finally:
            subprocess.run([*freeze, "thaw"], check=True)
        err = (tmp_path / "readonly.err").read_text()
        assert "Traceback" not in err
        lines = [line for line in err.splitlines() if line.startswith("robustemg grid: error:")]
        assert len(lines) == 1 and str(store) in lines[0] and "writable" in lines[0], err

        # b. Read-only in the middle: the third key's notebook freezes the store.
        (tmp_path / "freeze.txt").write_text(f"{store} {grid.runs[2].name}")
        try:
            proc = spawn(grid_args(grid_file, uri, tmp_path), tmp_path, "midway")
            started.append(proc)
            assert proc.wait(timeout=400) == 2
        finally:
            subprocess.run([*freeze, "thaw"], check=True)
            (tmp_path / "freeze.txt").unlink()
        err, out = (tmp_path / "midway.err").read_text(), (tmp_path / "midway.out").read_text()
        assert "Traceback" not in err
        assert len([line for line in err.splitlines() if line.startswith("robustemg grid: error:")]) == 1, err
        assert f"{grid.runs[0].name} FINISHED" in re.sub(r"\s+", " ", out)  # the outcome table is printed
        # The table agrees with the store: the run the store failed under is marked, with what
        # MLflow shows (RUNNING) and who closes it; so is the parent; the sweep at the next start ends both.
        table = outcome_rows(out)
        shown = {r.info.run_id: r.info.status for r in [*runs_of(uri, grid.name), *runs_of(uri, grid.name, "grid")]}
        assert table[grid.runs[2].name][0] == "FAILED*", out
        assert "MLflow still shows the run RUNNING; the next grid start closes it KILLED" in out, out
        assert re.search(r"parent run \w+ \(FAILED; MLflow still shows it RUNNING", out), out
        for key, (status, run_id) in table.items():
            assert shown[run_id] == ("RUNNING" if status.endswith("*") else status), (key, status, shown[run_id])
        left_open = table[grid.runs[2].name][1]

        # c. A rerun completes the grid; then the artifacts vanish and the resume rule notices.
        proc = spawn(grid_args(grid_file, uri, tmp_path), tmp_path, "rerun")
        started.append(proc)
        assert proc.wait(timeout=400) == 0, (tmp_path / "rerun.err").read_text()
        assert "closed 2 stale runs" in (tmp_path / "rerun.err").read_text()
        closed = make_client(uri).get_run(left_open)
        assert closed.info.status == "KILLED" and closed.data.tags["stale"] == "true"
        assert load_grid_results(grid, tracking_uri=uri).complete
        for path in sorted((store / "artifacts").rglob("*"), reverse=True):
            path.unlink() if path.is_file() else path.rmdir()
        dry = subprocess.run([sys.executable, "-m", "robustemg", *grid_args(grid_file, uri, tmp_path), "--dry-run"],
                             env=env(), capture_output=True, text=True, timeout=120)
        assert dry.stdout.count("has no results/per_mask.csv") == len(grid.runs), dry.stdout
        proc = spawn(grid_args(grid_file, uri, tmp_path), tmp_path, "after-delete")
        started.append(proc)
        assert proc.wait(timeout=400) == 0, (tmp_path / "after-delete.err").read_text()
        assert load_grid_results(grid, tracking_uri=uri).complete
    finally:
        subprocess.run([*freeze, "thaw"], check=False, capture_output=True)
        kill_groups(started)
