"""Shared tiny fixtures: hand-made MAT files and a small synthetic subject."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io

from robustemg.simulation.synthetic import write_subject_file

#: Sampling rate of the hand-made recordings (Hz): 0.2 s = 20 samples.
TINY_FS = 100.0
TINY_N = 400
#: (class, repetition, first sample, one past the last) of each labelled run.
TINY_RUNS = ((1, 1, 50, 80), (1, 2, 120, 150), (2, 1, 200, 240), (2, 2, 300, 330))


def tiny_value(grid: int, t: int, r: int, c: int) -> float:
    """The hand-made signal: every (grid, sample, row, column) has its own exact float32 value."""
    return float(grid * 100_000 + t * 64 + r * 8 + c)


def _tiny_recording() -> dict[str, np.ndarray]:
    """Variables in MATLAB layout: emg ``[t, r, c]`` (N, 8, 8), labels (N, 1)."""
    out = {}
    for grid, name in enumerate(("emg_extensors", "emg_flexors")):
        emg = np.empty((TINY_N, 8, 8))
        for t in range(TINY_N):
            for r in range(8):
                for c in range(8):
                    emg[t, r, c] = tiny_value(grid, t, r, c)
        out[name] = emg
    cls, rep = np.zeros((TINY_N, 1)), np.zeros((TINY_N, 1))
    for label, repetition, start, stop in TINY_RUNS:
        cls[start:stop], rep[start:stop] = label, repetition
    out.update({"adjusted_class": cls, "adjusted_repetition": rep})
    # Cue labels lead the adjusted ones by 5 samples.
    out.update({"class": np.roll(cls, -5, axis=0), "repetition": np.roll(rep, -5, axis=0)})
    out["fs"] = np.array([[TINY_FS]])
    return out


@pytest.fixture
def tiny_recording() -> dict[str, np.ndarray]:
    """A fresh copy of the hand-made recording (tests may edit it before writing)."""
    return _tiny_recording()


def _write_v73(path: Path, variables: dict[str, np.ndarray]) -> Path:
    """Write MATLAB-layout variables the way MATLAB v7.3 stores them, element by element.

    MATLAB is column-major, so an array ``[N, 8, 8]`` appears in HDF5 (and
    h5py) as ``(8, 8, N)`` with ``h5[c, r, t] = emg(t, r, c)``; a column
    vector ``[N, 1]`` appears as ``(1, N)``.
    """
    with h5py.File(path, "w", userblock_size=512) as f:
        for name, value in variables.items():
            value = np.asarray(value)
            if value.ndim == 3:
                n, rows, cols = value.shape
                stored = np.empty((cols, rows, n), dtype=value.dtype)
                for t in range(n):
                    for r in range(rows):
                        for c in range(cols):
                            stored[c, r, t] = value[t, r, c]
            else:
                stored = value.T
            f.create_dataset(name, data=stored).attrs["MATLAB_class"] = np.bytes_("double")
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema 1.00 ."
    with path.open("r+b") as fh:
        fh.write(header.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02IM")
    return path


def _write_v5(path: Path, variables: dict[str, np.ndarray]) -> Path:
    scipy.io.savemat(path, variables, format="5")
    return path


@pytest.fixture
def write_v73() -> Callable[[Path, dict[str, np.ndarray]], Path]:
    """``write_v73(path, variables)`` writes MATLAB-layout variables as a v7.3 (HDF5) file."""
    return _write_v73


@pytest.fixture
def write_v5() -> Callable[[Path, dict[str, np.ndarray]], Path]:
    """``write_v5(path, variables)`` writes MATLAB-layout variables as a v5 file."""
    return _write_v5


#: Settings of the small synthetic subject: 3 gestures x 5 repetitions at 1024 Hz, 31.5 s.
SMALL_SYNTHETIC = {
    "n_gestures": 3,
    "n_repetitions": 5,
    "fs": 1024.0,
    "movement_s": 1.5,
    "rest_s": 0.6,
}


@pytest.fixture(scope="session")
def synthetic_subject_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic subject written once per session (read-only for tests)."""
    return write_subject_file(tmp_path_factory.mktemp("synthetic") / "s1.mat", 7, **SMALL_SYNTHETIC)


# --------------------------------------------------------------------------- orchestration
# Fixtures of the grid, cluster, tracking and notebook tests (kept in one block).

import yaml  # noqa: E402

from robustemg.core.paths import repo_root  # noqa: E402

#: The ``parameters`` cell of a stub run notebook: the names the grid injects.
STUB_RUN_PARAMS = '''params_file = ""  # grid file
model = "cnn3d"
augmentation = "0"
subject = 1
overrides = {}
tracking_uri = None
run_id = None
output_dir = "."
'''


def _write_stub_notebook(path: Path, body: str, params: str | None = STUB_RUN_PARAMS) -> Path:
    """A notebook on the project's kernel: a ``parameters``-tagged cell (unless None), then ``body``."""
    import nbformat

    cells = []
    if params is not None:
        cell = nbformat.v4.new_code_cell(params)
        cell.metadata["tags"] = ["parameters"]
        cells.append(cell)
    cells.append(nbformat.v4.new_code_cell(body))
    nb = nbformat.v4.new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "robustemg", "display_name": "Python (robustemg)", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    nbformat.write(nb, path)
    return path


@pytest.fixture(scope="session")
def write_stub_notebook() -> Callable[..., Path]:
    """``write_stub_notebook(path, body, params=STUB_RUN_PARAMS)`` writes a stub run notebook."""
    return _write_stub_notebook


def _smoke_grid_file(folder: Path, *, name: str | None = None, notebook: Path | None = None) -> Path:
    """``params/smoke.yaml`` copied into ``folder``, its synthetic data cached in ``folder/data``.

    Synthetic subjects are cached per settings in the data folder; the copy keeps
    the test's away from the checkout's ``data/``. ``name`` renames the grid (its
    experiment), ``notebook`` replaces the run notebook.
    """
    folder.mkdir(parents=True, exist_ok=True)
    settings = yaml.safe_load((repo_root() / "params" / "smoke.yaml").read_text())
    settings["data"]["folder"] = str(folder / "data")
    if name is not None:
        settings["name"] = name
    if notebook is not None:
        settings["notebook"] = str(notebook)
    path = folder / f"{settings['name']}.yaml"
    path.write_text(yaml.safe_dump(settings, sort_keys=False))
    return path


@pytest.fixture(scope="session")
def smoke_grid_file() -> Callable[..., Path]:
    """``smoke_grid_file(folder, name=None, notebook=None)``: a copy of the smoke grid in ``folder``."""
    return _smoke_grid_file


@pytest.fixture(scope="session")
def _empty_store_template(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An empty MLflow SQLite database with MLflow's current schema.

    MLflow makes a new store's schema by running every migration, which takes
    seconds; a copy of a migrated, empty database opens at once. The template
    is kept in pytest's cache under MLflow's version, so a later session (or
    another xdist worker) reuses it; without the cache it is made once per session.
    """
    import mlflow

    from robustemg.experiment.tracking import make_client

    cache = getattr(request.config, "cache", None)
    if cache is None:  # -p no:cacheprovider
        folder = tmp_path_factory.mktemp("store-template")
    else:
        folder = Path(cache.mkdir(f"mlflow-{mlflow.__version__}-empty-store"))
    db = folder / "mlflow.db"
    if not db.exists():
        # Made beside the cache entry and renamed into place, so that a reader never sees half a store.
        scratch = tmp_path_factory.mktemp("store-template") / "mlflow.db"
        make_client(f"sqlite:///{scratch}")
        shutil.copyfile(scratch, db.with_suffix(f".{os.getpid()}.tmp"))
        os.replace(db.with_suffix(f".{os.getpid()}.tmp"), db)
    return db


@pytest.fixture(scope="session")
def sqlite_store(_empty_store_template: Path) -> Callable[[Path], str]:
    """``sqlite_store(db_path)``: an empty store at ``db_path`` (a copy of the template), its URI.

    Tests of what happens to a store that does not exist yet (creation,
    refusals that must create nothing) build their URI by hand instead.
    """

    def make(db: Path) -> str:
        db.parent.mkdir(parents=True, exist_ok=True)
        if db.exists():
            raise FileExistsError(f"{db}: a test store is made once, in a fresh folder")
        shutil.copyfile(_empty_store_template, db)
        return f"sqlite:///{db}"

    return make


# ----------------------------------------------------------------------------- torch threads


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """Every test runs torch on one thread (the machine's cores are shared), restored after."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the groups (--dist loadgroup)
def pytest_collection_modifyitems(config, items):
    """Order and group the tests for ``pytest -n auto --dist loadgroup`` (``make test``).

    - A test using a module-scoped fixture (a grid run through the notebooks, an MLflow
      server, a Dask cluster) joins its module's ``xdist_group``: the fixture is built once,
      on one worker, rather than once on each worker that happens to get one of its tests.
    - The ``slow`` tests first (file order kept within each kind): the end-to-end ones,
      minutes each on 2 cores, start while the quick ones fill the other workers' gaps,
      instead of one starting last and running alone.
    """
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d and d[-1].scope == "module" for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
