"""MLflow tracking: where the store is, how to reach it, and how a run logs into it.

The store is SQLite (MLflow 3 refuses a plain ``./mlruns`` file store) at
``<repo>/mlruns/mlflow.db`` with artifacts in ``<repo>/mlruns/artifacts/``; a URI
given explicitly, in ``MLFLOW_TRACKING_URI`` or in the grid file overrides it
(in that order). Every function takes the URI as an argument and talks to
MLflow through an :class:`mlflow.MlflowClient`, so nothing here touches
MLflow's global "active run" or global tracking URI.

Runs are told apart by the tag ``kind``: ``grid`` (the parent run of one grid
invocation), ``run`` (one (model, augmentation, subject) child), ``summary``
(the summary notebook) and ``interactive`` (a notebook opened by hand).
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from ..core.paths import repo_root

if TYPE_CHECKING:  # heavy imports only for type checkers; mlflow is imported lazily
    from mlflow import MlflowClient
    from mlflow.entities import Run

    from .config import Grid

__all__ = [
    "SAVED_VIEW_PREFIX",
    "ACCURACY_VIEW",
    "SUMMARY_VIEW",
    "saved_view_value",
    "accuracy_view_state",
    "summary_view_state",
    "set_saved_view",
    "set_accuracy_view",
    "quiet_artifact_downloads",
    "TERMINAL_STATUSES",
    "StoreError",
    "store_operation",
    "store_advice",
    "default_tracking_uri",
    "absolute_sqlite",
    "resolve_tracking_uri",
    "artifact_root",
    "ui_command",
    "has_credentials",
    "make_client",
    "sqlite_db_path",
    "mask_credentials",
    "uri_password",
    "safe_name",
    "search_all_runs",
    "get_or_create_experiment",
    "runs_table_url",
    "EXPERIMENT_KIND_TAG",
    "EXPERIMENT_KIND",
    "git_tags",
    "flatten_params",
    "search_runs_frame",
    "RunLogger",
]

#: Statuses MLflow treats as the end of a run.
TERMINAL_STATUSES = ("FINISHED", "FAILED", "KILLED")
# MLflow pages search results; 1000 is its maximum page size for SQL stores.
_PAGE_SIZE = 1000
# SQLite stores this process has opened once under the creation lock (see make_client).
_OPENED: set[str] = set()
_CAUSE_CHARS = 200


class StoreError(RuntimeError):
    """An MLflow store operation failed (read-only, full, corrupt or unreachable store).

    The message is one line: the store, what failed, the cause and what to do.
    ``what`` and ``cause`` are kept apart (empty when unknown), so that a message
    made on a worker can be worded again by the driver, which knows the store behind
    the worker's URI (:func:`store_operation`'s ``store``).
    """

    def __init__(self, message: str, *, what: str = "", cause: str = "") -> None:
        super().__init__(message)
        self.what, self.cause = what, cause


# --------------------------------------------------------------------------- store


#: The experiment tag the MLflow UI reads to open an experiment on its runs (not its GenAI pages).
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
#: Where ``make ui`` serves the MLflow UI.
DEFAULT_UI_URL = "http://127.0.0.1:5000"


def default_tracking_uri() -> str:
    """``sqlite:///<abs repo root>/mlruns/mlflow.db`` (an absolute URI: four slashes)."""
    return f"sqlite:///{repo_root() / 'mlruns' / 'mlflow.db'}"


def absolute_sqlite(uri: str) -> str:
    """Make a relative ``sqlite:///x.db`` absolute (against the cwd).

    Notebooks run with their own folder as cwd, so a relative database path
    would point at a different file inside the notebook than in the driver.
    """
    prefix = "sqlite:///"
    if not uri.startswith(prefix):
        return uri
    path = uri[len(prefix) :]
    if path.startswith("/") or path in ("", ":memory:"):
        return uri
    return f"{prefix}{(Path.cwd() / path).resolve()}"


def resolve_tracking_uri(explicit: str | None = None, grid: Grid | None = None) -> str:
    """The tracking URI to use: explicit > ``MLFLOW_TRACKING_URI`` > grid file > default.

    Parameters
    ----------
    explicit : str, optional
        A URI given on the command line or as a notebook parameter.
    grid : Grid, optional
        A loaded grid whose file may name a ``tracking_uri``.

    Returns
    -------
    str
        The URI; relative SQLite paths are made absolute against the cwd.
    """
    for candidate in (explicit, os.environ.get("MLFLOW_TRACKING_URI"), getattr(grid, "tracking_uri", None)):
        if candidate:
            return absolute_sqlite(str(candidate))
    return default_tracking_uri()


# scheme://user:PASSWORD@host... and ...?password=PASSWORD&... in any text.
_URI_PASSWORD = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*://[^\s:/@]*:)([^\s@/]+)(@)")
_QUERY_PASSWORD = re.compile(r"((?:password|passwd|pwd)=)([^&\s]+)", re.IGNORECASE)


def mask_credentials(text: str, secrets: Iterable[str] = ()) -> str:
    """``text`` with the passwords of any URIs in it (and each of ``secrets``) replaced by ``***``.

    ``postgresql://alice:S3cretPW@host/db`` becomes ``postgresql://alice:***@host/db``;
    ``secrets`` masks a password wherever else it appears (a log that quotes it).
    """
    text = _QUERY_PASSWORD.sub(r"\1***", _URI_PASSWORD.sub(r"\1***\3", str(text)))
    for secret in secrets:
        if secret:
            text = text.replace(secret, "***")
    return text


def has_credentials(uri: str | None) -> bool:
    """Whether ``uri`` holds a password (user info or a ``password=`` query), i.e. is secret."""
    if not uri:
        return False
    return mask_credentials(uri) != uri


def uri_password(uri: str) -> str | None:
    """The password in ``uri``'s user info (``scheme://user:PASSWORD@host``), or None."""
    match = _URI_PASSWORD.search(uri or "")
    return None if match is None else match.group(2)


def sqlite_db_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI, or None for other (or in-memory) stores."""
    prefix = "sqlite:///"
    if uri.startswith(prefix) and uri[len(prefix) :] not in ("", ":memory:"):
        return Path(uri[len(prefix) :])
    return None


def artifact_root(tracking_uri: str) -> Path | None:
    """Where artifacts of a SQLite store live: ``artifacts/`` next to the database file.

    Returns None for other stores (an ``mlflow server`` chooses its own root).
    """
    db = sqlite_db_path(tracking_uri)
    return None if db is None else db.parent / "artifacts"


def ui_command(tracking_uri: str) -> str:
    """How to open the MLflow UI on this store (``make ui`` for the default store)."""
    if tracking_uri == default_tracking_uri():
        return "make ui   (MLflow UI on http://127.0.0.1:5000)"
    root = artifact_root(tracking_uri)
    if root is None:
        return f"open the MLflow server at {mask_credentials(tracking_uri)}"
    return f"python -m robustemg ui --tracking-uri {tracking_uri}   (MLflow UI on http://127.0.0.1:5000)"


def make_client(tracking_uri: str) -> MlflowClient:
    """An :class:`mlflow.MlflowClient` on ``tracking_uri``, creating a SQLite store if needed.

    With a password in ``tracking_uri``, MLflow's "View run ... at: URL" lines are turned
    off for this process (they would print the password).

    The first connection to a SQLite store creates (or migrates) its schema.
    Two processes doing that at once on a new store collide (``duplicate column
    name``), so each process makes its first connection to a store under a
    file lock beside the database (``mlflow.db.lock``); later clients skip it.
    """
    from mlflow import MlflowClient

    if has_credentials(tracking_uri):
        # MLflow prints "View run NAME at: <tracking URI>/#/..." when a run ends on a server,
        # password included: that line reaches terminals, logs and notebook outputs.
        os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"
    db = sqlite_db_path(tracking_uri)
    if db is None or tracking_uri in _OPENED:
        return MlflowClient(tracking_uri=tracking_uri)
    db.parent.mkdir(parents=True, exist_ok=True)
    with _file_lock(db.with_name(db.name + ".lock")):
        client = MlflowClient(tracking_uri=tracking_uri)  # opens the store: creates its tables
        client.search_experiments(max_results=1)
    _OPENED.add(tracking_uri)
    return client


@contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    """An exclusive :class:`filelock.FileLock` on ``path``; no lock where the file cannot be
    written (a read-only store)."""
    from filelock import FileLock

    lock = FileLock(path, mode=0o644, thread_local=False)
    try:
        lock.acquire()
    except OSError:  # PermissionError, a read-only file system: open the store unlocked
        yield
        return
    try:
        yield
    finally:
        lock.release(force=True)


def _root_cause(err: BaseException) -> str:
    """The innermost error's message, first line, cut to a readable length."""
    seen = err
    while (inner := seen.__cause__ or seen.__context__) is not None:
        seen = inner
    if type(seen).__module__.startswith("sqlalchemy"):  # "(sqlite3.OperationalError) msg [SQL: ...]"
        seen = getattr(seen, "orig", None) or seen
    text = str(seen).strip().splitlines()[0] if str(seen).strip() else type(seen).__name__
    text = re.sub(r"^\([\w.]+\)\s*", "", text)
    return text if len(text) <= _CAUSE_CHARS else text[: _CAUSE_CHARS - 3] + "..."


#: What SQLite says about a file that is not a (whole) database.
_CORRUPT = ("file is not a database", "database disk image is malformed", "not a database")


def store_advice(tracking_uri: str, cause: str = "") -> str:
    """What to do about a failing store, in words (``cause``: the error, to tell corruption apart)."""
    db = sqlite_db_path(tracking_uri)
    if db is not None and any(c in cause for c in _CORRUPT):
        return (f"{db} is not a valid SQLite database (corrupt, truncated or overwritten); free space "
                f"will not help: move it aside (mv {db} {db}.corrupt) and rerun to start a new store, "
                f"or restore it from a backup; the runs' artifacts (results/per_mask.csv, models, notebooks) "
                f"are kept beside it in {artifact_root(tracking_uri)}")
    if db is not None:
        return (f"check that {db.parent} is writable and has free space (or give another --tracking-uri), "
                "then rerun the same command: finished runs are kept")
    return f"check that the tracking server or database at {tracking_uri} is up and writable, then rerun"


def store_error(tracking_uri: str, what: str, cause: str, *, store: str | None = None) -> StoreError:
    """The one-line :class:`StoreError` for ``what`` failing on ``tracking_uri`` with ``cause``.

    ``store``: the store the user named, where ``tracking_uri`` is the grid driver's own
    server in front of it (``--workers`` on a SQLite file): the advice is about that file
    (free space, corruption), not about a server the user never started.
    """
    store = store or tracking_uri
    passwords = [uri_password(u) or "" for u in {tracking_uri, store}]
    via = "" if store == tracking_uri else f" (through {tracking_uri})"
    return StoreError(mask_credentials(
        f"the MLflow store {store}{via} could not {what}: {cause}; {store_advice(store, cause)}", passwords,
    ), what=what, cause=cause)


@contextmanager
def store_operation(tracking_uri: str, what: str, *, store: str | None = None) -> Iterator[None]:
    """Turn any failure of the MLflow calls inside into a one-line :class:`StoreError`.

    Parameters
    ----------
    tracking_uri : str
        The URI the calls use, named in the message.
    what : str
        What the block does, e.g. "create the parent run".
    store : str, optional
        The store behind ``tracking_uri`` when that is the driver's own server (:func:`store_error`).
    """
    try:
        yield
    except StoreError:
        raise
    except Exception as err:
        raise store_error(tracking_uri, what, _root_cause(err), store=store) from err


@contextmanager
def quiet_artifact_downloads() -> Iterator[None]:
    """Turn off MLflow's per-download tqdm bar (in a notebook each is a ``Downloading artifacts`` widget)."""
    name = "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"
    before = os.environ.get(name)
    os.environ[name] = "false"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before


def safe_name(name: str) -> str:
    """``name`` with anything but letters, digits, ``._-`` replaced, for folder names."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "experiment"


def get_or_create_experiment(name: str, tracking_uri: str) -> str:
    """The id of experiment ``name``, creating (or restoring a deleted) one if needed.

    For a SQLite store the experiment's artifact location is
    ``<store folder>/artifacts/<name>``: without it MLflow would put artifacts
    in ``./mlruns`` relative to whatever the cwd happens to be. The experiment
    gets the saved view :data:`ACCURACY_VIEW` the runs-table links open.
    """
    from mlflow.exceptions import MlflowException

    if not name:
        raise ValueError(f"experiment name = {name!r}: expected a non-empty string")
    client = make_client(tracking_uri)
    experiment = client.get_experiment_by_name(name)
    if experiment is not None:
        if experiment.lifecycle_stage == "deleted":
            client.restore_experiment(experiment.experiment_id)
        if experiment.tags.get(EXPERIMENT_KIND_TAG) != EXPERIMENT_KIND:
            client.set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
        if SAVED_VIEW_PREFIX + ACCURACY_VIEW not in experiment.tags:
            set_accuracy_view(client, experiment.experiment_id)
        return experiment.experiment_id
    root = artifact_root(tracking_uri)
    location = None if root is None else (root / safe_name(name)).as_uri()
    try:
        return client.create_experiment(
            name, artifact_location=location, tags={
                EXPERIMENT_KIND_TAG: EXPERIMENT_KIND,
                # The view the printed runs-table links open (the grid rewrites it with its rates).
                SAVED_VIEW_PREFIX + ACCURACY_VIEW: saved_view_value("accuracy by run", accuracy_view_state()),
            }
        )
    except MlflowException:
        # Another process (a parallel grid, a Dask worker) created it meanwhile.
        experiment = client.get_experiment_by_name(name)
        if experiment is None:
            raise
        return experiment.experiment_id


#: Experiment tags under this prefix are the MLflow UI's saved views of the runs table
#: (MLflow 3.18: listed in the runs page's *Views* menu, opened by ``?viewStateShareKey=<id>``).
SAVED_VIEW_PREFIX = "mlflow.sharedViewState."
#: The saved view the printed runs-table links open: training runs, accuracy columns.
ACCURACY_VIEW = "accuracy"
#: The saved view of the summary runs and their headline metrics.
SUMMARY_VIEW = "summary"
_DEFAULT_RATES = (0.0, 0.1, 0.25, 0.5, 0.75)
_RUN_NAME_COLUMN = "attributes.`Run Name`"


def _metric_column(name: str) -> str:
    return f"metrics.`{name}`"


def saved_view_value(name: str, state: Mapping[str, Any], created_ms: int | None = None) -> str:
    """The tag value of a saved view: MLflow 3.18's envelope ``{name, createdAt, updatedAt, state}``.

    ``state`` holds the runs table's search facets (``searchFilter``, ``orderByKey``,
    ``orderByAsc``) and UI state (``selectedColumns``, ``columnOrder``, ``columnWidths``);
    the UI reads it as JSON text. A column width applies only to a column listed in
    ``columnOrder`` (MLflow's runs table applies widths through the order list).
    """
    now = int(time.time() * 1000)
    created = now if created_ms is None else created_ms
    return json.dumps({"name": name, "createdAt": created, "updatedAt": now,
                       "state": json.dumps(dict(state), sort_keys=True)})


def accuracy_view_state(rates: Iterable[float] = _DEFAULT_RATES) -> dict[str, Any]:
    """The accuracy view: every training run (``tags.kind = 'run'``) by name, ``acc_<rate>`` columns.

    The run-name column is widened so ``capsnet3d-augcombined-s1`` is not cut.
    """
    # The names of robustemg.experiment.run.rate_metric_name (not imported: it pulls in torch).
    columns = [_metric_column(f"acc_{round(float(r) * 100):d}") for r in sorted(rates)]
    return {"searchFilter": "tags.kind = 'run'", "orderByKey": "tags.`mlflow.runName`", "orderByAsc": True,
            "selectedColumns": columns + ["tags.`model`", "tags.`augmentation`", "tags.`subject`"],
            "columnOrder": [_RUN_NAME_COLUMN], "columnWidths": {_RUN_NAME_COLUMN: 250}}


def summary_view_state(metric_names: Iterable[str]) -> dict[str, Any]:
    """The summary view: the summary runs, newest first, with the given headline metric columns.

    The metric columns are widened to show names like ``acc_capsnet3d_augcombined_75`` whole.
    """
    names = list(metric_names)
    columns = [_metric_column(m) for m in names]
    widths = {_RUN_NAME_COLUMN: 230, **{c: 7 * len(m) + 40 for c, m in zip(columns, names, strict=True)}}
    return {"searchFilter": "tags.kind = 'summary'", "orderByKey": "attributes.start_time", "orderByAsc": False,
            "selectedColumns": columns, "columnOrder": [_RUN_NAME_COLUMN, *columns], "columnWidths": widths}


def set_saved_view(client: MlflowClient, experiment_id: str, view_id: str, name: str,
                   state: Mapping[str, Any]) -> None:
    """Create or update saved view ``view_id`` of an experiment (written only when its state changed)."""
    key = SAVED_VIEW_PREFIX + view_id
    current = client.get_experiment(experiment_id).tags.get(key)
    created = None
    if current is not None:
        try:
            old = json.loads(current)
            if json.loads(old["state"]) == json.loads(json.dumps(dict(state))) and old.get("name") == name:
                return
            created = int(old["createdAt"])
        except (ValueError, KeyError, TypeError):  # a view edited into something else: rewrite it
            pass
    client.set_experiment_tag(experiment_id, key, saved_view_value(name, state, created))


def set_accuracy_view(client: MlflowClient, experiment_id: str, rates: Iterable[float] | None = None) -> None:
    """The experiment's accuracy view (:func:`accuracy_view_state`); ``rates`` None keeps an existing one."""
    if rates is None:
        if SAVED_VIEW_PREFIX + ACCURACY_VIEW in client.get_experiment(experiment_id).tags:
            return
        rates = _DEFAULT_RATES
    set_saved_view(client, experiment_id, ACCURACY_VIEW, "accuracy by run", accuracy_view_state(rates))


def runs_table_url(tracking_uri: str, experiment_id: str, ui_url: str = DEFAULT_UI_URL,
                   view: str | None = ACCURACY_VIEW) -> str:
    """The MLflow UI's runs table of an experiment, opened on a saved view.

    ``<ui>/#/experiments/<id>/runs?viewStateShareKey=accuracy&workflowType=machine_learning``.
    An http(s) tracking URI is itself the UI; a SQLite store is seen through
    ``make ui`` at ``ui_url``. ``view`` None: the plain table. A password in the
    tracking URI is masked (the link is printed and logged; the browser asks for it).
    """
    base = mask_credentials(tracking_uri) if tracking_uri.startswith(("http://", "https://")) else ui_url
    # workflowType picks the UI's "Model training" mode; without it MLflow 3 opens its GenAI pages
    # (MLflow 3.18 ignores the experiment's mlflow.experimentKind tag for this).
    query = ("" if view is None else f"viewStateShareKey={view}&") + "workflowType=machine_learning"
    return f"{base.rstrip('/')}/#/experiments/{experiment_id}/runs?{query}"


def git_tags(path: str | os.PathLike | None = None) -> dict[str, str]:
    """``{"git_commit": sha, "git_dirty": "true"/"false"}`` of the checkout at ``path``.

    ``path`` defaults to :func:`repo_root`. Outside a git checkout (or without
    git) both values are ``"unknown"``; this never raises. Untracked files
    count as dirty: a new module that is not committed changes what runs.
    """
    cwd = Path(path) if path is not None else repo_root()
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain"], cwd=cwd, capture_output=True, text=True, timeout=30, check=True
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": "unknown", "git_dirty": "unknown"}
    return {"git_commit": commit or "unknown", "git_dirty": "true" if status.strip() else "false"}


# --------------------------------------------------------------------------- params


def _param_limit() -> int:
    from mlflow.utils.validation import MAX_PARAM_VAL_LENGTH

    return int(MAX_PARAM_VAL_LENGTH)


def _stringify(value: Any) -> str:
    if isinstance(value, list | tuple):
        return json.dumps(list(value), default=str)
    if isinstance(value, Mapping):  # only an empty mapping reaches here (see flatten_params)
        return json.dumps(dict(value), default=str)
    return str(value)


def flatten_params(params: Mapping[str, Any], *, max_length: int | None = None) -> dict[str, str]:
    """Flatten nested settings to ``{"train.epochs": "2", ...}`` with string values.

    Lists become JSON (``[0.0, 0.1]``), an empty mapping ``{}``; values longer
    than MLflow's parameter limit (``max_length``, default
    ``mlflow.utils.validation.MAX_PARAM_VAL_LENGTH``) are cut and end in ``...``.

    Parameters
    ----------
    params : mapping
        Possibly nested settings.
    max_length : int, optional
        Longest value kept.

    Returns
    -------
    dict of str to str
    """
    limit = _param_limit() if max_length is None else int(max_length)
    if limit < 4:
        raise ValueError(f"max_length = {limit}: expected at least 4 (room for '...')")
    flat: dict[str, str] = {}

    def walk(node: Mapping[str, Any], prefix: str) -> None:
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, Mapping) and value:
                walk(value, f"{name}.")
            else:
                text = _stringify(value)
                flat[name] = text if len(text) <= limit else text[: limit - 3] + "..."

    walk(params, "")
    return flat


def _chunks(items: list, size: int) -> Iterable[list]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


# --------------------------------------------------------------------------- RunLogger


class RunLogger:
    """Logs one run's params, metrics and artifacts to MLflow through a client.

    Use :meth:`open`: with ``run_id`` (the grid created the run) the logger
    attaches and never ends the run, since the grid owns its status; without
    it (interactive use) it creates a run in ``experiment_name`` and
    :meth:`close` ends it. Also a context manager: leaving the block with an
    exception closes an owned run as FAILED.

    Parameters
    ----------
    client : MlflowClient
    run_id : str
    owns_run : bool
        Whether :meth:`close` terminates the run.
    tracking_uri : str
    """

    def __init__(self, client: MlflowClient, run_id: str, *, owns_run: bool, tracking_uri: str):
        self._client = client
        self._run_id = run_id
        self._owns_run = owns_run
        self._closed = False
        self.tracking_uri = tracking_uri

    @classmethod
    def open(
        cls,
        tracking_uri: str | None = None,
        run_id: str | None = None,
        experiment_name: str = "interactive",
        *,
        run_name: str | None = None,
        tags: Mapping[str, Any] | None = None,
    ) -> RunLogger:
        """Attach to run ``run_id`` or create a run in ``experiment_name``.

        Parameters
        ----------
        tracking_uri : str, optional
            Resolved with :func:`resolve_tracking_uri` (explicit > env > default).
        run_id : str, optional
            An existing run (created by the grid). It must exist and not have
            ended.
        experiment_name : str
            Experiment of a new run (ignored with ``run_id``).
        run_name : str, optional
            Name of a new run.
        tags : mapping, optional
            Extra tags of a new run (it always gets ``kind=interactive`` and the
            git tags unless given).
        """
        uri = resolve_tracking_uri(tracking_uri)
        client = make_client(uri)
        if run_id:
            from mlflow.exceptions import MlflowException

            try:
                run = client.get_run(run_id)
            except MlflowException as err:
                raise ValueError(f"run_id = {run_id!r}: no such run in the store {uri}") from err
            if run.info.status in TERMINAL_STATUSES:
                raise ValueError(
                    f"run_id = {run_id!r}: the run has already ended ({run.info.status}); "
                    "expected a RUNNING run created by the grid"
                )
            return cls(client, run_id, owns_run=False, tracking_uri=uri)
        experiment_id = get_or_create_experiment(experiment_name, uri)
        all_tags = {"kind": "interactive", **git_tags(), **{k: str(v) for k, v in (tags or {}).items()}}
        run = client.create_run(experiment_id, tags=all_tags, run_name=run_name)
        return cls(client, run.info.run_id, owns_run=True, tracking_uri=uri)

    # -- identity
    @property
    def run_id(self) -> str:
        """The MLflow run id."""
        return self._run_id

    @property
    def owns_run(self) -> bool:
        """True when :meth:`close` ends the run (interactive mode)."""
        return self._owns_run

    @property
    def artifact_uri(self) -> str:
        """Where this run's artifacts are stored."""
        return self._client.get_run(self._run_id).info.artifact_uri

    @property
    def client(self) -> MlflowClient:
        """The underlying client (for anything the logger does not wrap)."""
        return self._client

    # -- params, tags, metrics
    def log_params(self, params: Mapping[str, Any]) -> dict[str, str]:
        """Log (nested) params flattened to ``a.b`` keys with string values; returns them.

        MLflow params are write-once: logging an existing key with a different
        value raises ``MlflowException``.
        """
        from mlflow.entities import Param
        from mlflow.utils.validation import MAX_PARAMS_TAGS_PER_BATCH

        flat = flatten_params(params)
        entries = [Param(k, v) for k, v in flat.items()]
        for chunk in _chunks(entries, MAX_PARAMS_TAGS_PER_BATCH):
            self._client.log_batch(self._run_id, params=chunk)
        return flat

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set tags (values stringified; later values replace earlier ones)."""
        from mlflow.entities import RunTag
        from mlflow.utils.validation import MAX_PARAMS_TAGS_PER_BATCH

        entries = [RunTag(str(k), str(v)) for k, v in tags.items()]
        for chunk in _chunks(entries, MAX_PARAMS_TAGS_PER_BATCH):
            self._client.log_batch(self._run_id, tags=chunk)

    def log_metric(self, key: str, value: Any, step: int | None = None) -> None:
        """Log one metric value (a float-convertible number) at ``step`` (default 0)."""
        self.log_metrics({key: value}, step=step)

    def log_metrics(self, metrics: Mapping[str, Any], step: int | None = None) -> None:
        """Log several metrics at one ``step`` in one request.

        Raises
        ------
        ValueError
            If a value is not a real number (NaN is allowed and logged as NaN).
        """
        from mlflow.entities import Metric
        from mlflow.utils.validation import MAX_METRICS_PER_BATCH

        timestamp_ms = int(time.time() * 1000)
        entries = []
        for key, value in metrics.items():
            try:
                number = float(value)
            except (TypeError, ValueError) as err:
                raise ValueError(f"metric {key!r} = {value!r}: expected a real number") from err
            if math.isinf(number):
                raise ValueError(f"metric {key!r} = {value!r}: expected a finite number or NaN")
            entries.append(Metric(str(key), number, timestamp_ms, int(step or 0)))
        for chunk in _chunks(entries, MAX_METRICS_PER_BATCH):
            self._client.log_batch(self._run_id, metrics=chunk)

    # -- artifacts
    def log_dict(self, obj: Any, artifact_file: str) -> None:
        """Log a JSON-able object as JSON (or YAML for a ``.yaml``/``.yml`` name)."""
        self._client.log_dict(self._run_id, obj, artifact_file)

    def log_text(self, text: str, artifact_file: str) -> None:
        """Log a string as a text file."""
        self._client.log_text(self._run_id, text, artifact_file)

    def log_dataframe(self, df: pd.DataFrame, artifact_file: str) -> None:
        """Log a DataFrame as CSV without its index (``artifact_file`` must end in ``.csv``)."""
        if not str(artifact_file).endswith(".csv"):
            raise ValueError(f"artifact_file = {artifact_file!r}: expected a name ending in '.csv'")
        if not isinstance(df, pd.DataFrame):
            raise ValueError(f"df is a {type(df).__name__}: expected a pandas DataFrame")
        self._client.log_text(self._run_id, df.to_csv(index=False), artifact_file)

    def log_figure(self, fig: Any, artifact_file: str) -> None:
        """Log a matplotlib (or plotly) figure as an image file."""
        self._client.log_figure(self._run_id, fig, artifact_file)

    def log_state_dict(self, model: Any, artifact_file: str = "model/state_dict.pt") -> None:
        """Log a model's ``state_dict`` (tensors moved to CPU) with ``torch.save``.

        The file loads with ``torch.load(path, weights_only=True)`` on any
        machine, GPU or not.

        Parameters
        ----------
        model : torch.nn.Module or mapping of str to Tensor
        artifact_file : str
        """
        import torch

        state = model.state_dict() if hasattr(model, "state_dict") else model
        if not isinstance(state, Mapping):
            raise ValueError(
                f"model is a {type(model).__name__}: expected a torch.nn.Module or a state_dict mapping"
            )
        state = {k: (v.detach().cpu() if isinstance(v, torch.Tensor) else v) for k, v in state.items()}
        folder, _, name = str(artifact_file).rpartition("/")
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            torch.save(state, path)
            self._client.log_artifact(self._run_id, str(path), artifact_path=folder or None)

    def log_model(self, model: Any, artifact_file: str | None = None) -> None:
        """Log a decoder as one self-describing file (name, hyper-parameters, weights).

        :func:`robustemg.models.load_model` rebuilds it from ``runs:/<run id>``
        without the grid file; the file loads with ``torch.load(..., weights_only=True)``.

        Parameters
        ----------
        model : robustemg.models.Decoder
        artifact_file : str, optional
            Default :data:`robustemg.models.MODEL_ARTIFACT` (``model/model.pt``).
        """
        from ..models import MODEL_ARTIFACT, save_model

        artifact_file = artifact_file or MODEL_ARTIFACT
        folder, _, name = artifact_file.rpartition("/")
        with tempfile.TemporaryDirectory() as tmp:
            path = save_model(model, Path(tmp) / name)
            self._client.log_artifact(self._run_id, str(path), artifact_path=folder or None)

    def log_artifact(self, local_path: str | os.PathLike, artifact_path: str | None = None) -> None:
        """Log a file or a whole folder under ``artifact_path``."""
        path = Path(local_path)
        if path.is_dir():
            self._client.log_artifacts(self._run_id, str(path), artifact_path=artifact_path)
        elif path.is_file():
            self._client.log_artifact(self._run_id, str(path), artifact_path=artifact_path)
        else:
            raise FileNotFoundError(f"local_path = {str(path)!r}: no such file or folder")

    # -- lifetime
    def close(self, status: str = "FINISHED") -> None:
        """End an owned run with ``status``; an attached run is left to its owner."""
        if status not in TERMINAL_STATUSES:
            raise ValueError(f"status = {status!r}: expected one of {list(TERMINAL_STATUSES)}")
        if self._owns_run and not self._closed:
            self._client.set_terminated(self._run_id, status=status)
        self._closed = True

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is KeyboardInterrupt:
            self.close("KILLED")
        else:
            self.close("FAILED" if exc_type is not None else "FINISHED")

    def __repr__(self) -> str:
        mode = "interactive" if self._owns_run else "attached"
        return f"RunLogger(run_id={self._run_id!r}, {mode}, tracking_uri={self.tracking_uri!r})"


# --------------------------------------------------------------------------- search


def search_all_runs(client: MlflowClient, experiment_ids: list[str], filter_string: str) -> list[Run]:
    """All runs matching ``filter_string``, newest first, across result pages."""
    runs: list[Run] = []
    token = None
    while True:
        page = client.search_runs(
            experiment_ids,
            filter_string=filter_string,
            max_results=_PAGE_SIZE,
            order_by=["attributes.start_time DESC"],
            page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def search_runs_frame(runs: list[Run]) -> pd.DataFrame:
    """Runs as a DataFrame laid out like ``mlflow.search_runs``.

    Columns ``run_id, experiment_id, status, artifact_uri, start_time, end_time``
    then ``metrics.*``, ``params.*``, ``tags.*`` (one row per run, missing
    values as NaN / None).
    """
    rows = []
    for run in runs:
        info = run.info
        row: dict[str, Any] = {
            "run_id": info.run_id,
            "experiment_id": info.experiment_id,
            "status": info.status,
            "artifact_uri": info.artifact_uri,
            "start_time": pd.to_datetime(info.start_time, unit="ms", utc=True),
            "end_time": pd.to_datetime(info.end_time, unit="ms", utc=True),
        }
        row.update({f"metrics.{k}": v for k, v in run.data.metrics.items()})
        row.update({f"params.{k}": v for k, v in run.data.params.items()})
        row.update({f"tags.{k}": v for k, v in run.data.tags.items()})
        rows.append(row)
    base = ["run_id", "experiment_id", "status", "artifact_uri", "start_time", "end_time"]
    frame = pd.DataFrame(rows, columns=None if rows else base)
    extra = sorted(c for c in frame.columns if c not in base)
    # mlflow.search_runs order: metrics, then params, then tags.
    extra.sort(key=lambda c: ("metrics.", "params.", "tags.").index(c.split(".", 1)[0] + "."))
    return frame[base + extra]
