"""The ``run`` subcommand.

``run --model M --augmentation A --subject N [--params FILE] [--synthetic | --data DIR] [--source NAME] [--set K=V ...]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from robustemg.cli.common import (
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    _error,
    parse_assignments,
    subcommand,
)

#: The one logging rule, shown by ``run --help`` (and the README).
LOGGING_RULE = (
    "Every training run is logged to MLflow the same way, whatever starts it: in the experiment "
    "named by its grid file's `name` (demo for params/demo.yaml), as a run named "
    "MODEL-augA-sN with the tags kind=run, param_hash, run_key and launcher. `grid` makes them "
    "children of one parent run per invocation; papermill, JupyterLab and `run --track` make "
    "standalone runs that `summary` and the grid's resume rule count the same. `run` without "
    "--track logs nothing (it says so)."
)


def _subject_number(text: str) -> int:
    """argparse type of ``--subject``: subjects are numbered from 1 (s1.mat)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a subject number >= 1") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: subjects are numbered from 1 (s1.mat ... s20.mat)")
    return value


@subcommand
def add_run(subparsers: Any) -> None:
    """``run --model M --augmentation A --subject N [--params FILE] [--synthetic | --data DIR] [--source NAME] [--set K=V ...]``."""
    p = subparsers.add_parser(
        "run",
        help="train and evaluate one (model, augmentation, subject) in this process",
        description="Train one model on one subject with the grid file's settings, test it under "
        "0/10/25/50/75% electrode dropout, and print its accuracy row; no notebook, no kernel. "
        + LOGGING_RULE,
    )
    p.add_argument("--model", required=True, help="cnn3d, capsnet3d or lda")
    p.add_argument("--augmentation", required=True, help="0, 0.1, 0.25, 0.5, 0.75, combined, online, faults or faults+combined")
    p.add_argument("--subject", required=True, type=_subject_number, help="subject number (1-based: s1.mat)")
    p.add_argument("--session", type=_subject_number, help="training session, for a grid with grid.session "
                   "(default: its only one)")
    p.add_argument("--params", help="grid file whose settings to use (default params/demo.yaml)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--synthetic", action="store_true", help="use synthetic data (--source synthetic)")
    source.add_argument("--data", metavar="DIR", help="folder of recordings (data.folder); the source is "
                        "--source, else the first recorded source registered (database: s1.mat..s20.mat)")
    p.add_argument("--source", metavar="NAME", help="data source of robustemg.sources (data.source), "
                   "e.g. database or synthetic")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides",
                   help="override a setting, e.g. train.epochs=2; repeatable")
    p.add_argument("--track", action="store_true",
                   help="log the run to MLflow, in the grid file's experiment like a grid run")
    p.add_argument("--tracking-uri", help="MLflow tracking URI of a tracked run (same precedence as for grid)")
    p.set_defaults(func=cmd_run)


def _params_file(path: str | None) -> Path:
    from ..core.paths import repo_root
    from ..orchestration.standalone import resolve_params_file

    return resolve_params_file(path or str(repo_root() / "params" / "demo.yaml"))


def _run_config(args: argparse.Namespace) -> dict:
    from ..experiment.config import load_run_config
    from ..sources import get_source, source_names

    overrides: dict[str, Any] = {}
    name = getattr(args, "source", None)
    if name is not None and name not in source_names():
        raise UsageError(f"--source {name}: expected one of {list(source_names())}")
    if args.synthetic:
        made = [n for n in source_names() if not get_source(n).recorded]
        if name is not None and name not in made:
            raise UsageError(f"--synthetic and --source {name}: {name!r} is a recorded source")
        overrides["data.source"] = name or made[0]
    elif args.data:
        recorded = [n for n in source_names() if get_source(n).recorded]
        overrides.update({"data.source": name or recorded[0], "data.folder": str(Path(args.data).resolve())})
    elif name is not None:
        overrides["data.source"] = name
    overrides.update(parse_assignments(args.overrides, option="--set"))
    return load_run_config(
        _params_file(args.params), model=args.model, augmentation=args.augmentation,
        subject=args.subject, session=getattr(args, "session", None), overrides=overrides,
    )


def _accuracy_table(cfg: dict, accuracy_by_rate: dict) -> str:
    rates = sorted(accuracy_by_rate)
    head = ["model", "augmentation", "subject", *(f"{r:.0%}" for r in rates)]
    row = [str(cfg["model"]), str(cfg["augmentation"]), str(cfg["subject"]),
           *(f"{100 * accuracy_by_rate[r]:.1f}" for r in rates)]
    widths = [max(len(h), len(v)) for h, v in zip(head, row, strict=True)]
    line = "  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))
    values = "  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True))
    return f"accuracy (%) by test dropout rate\n{line}\n{values}"


def _input_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean bad input to ``run``/``stream`` (data, weights, settings): one line, exit 2."""
    import pickle
    import zipfile

    from ..data.segments import DatabaseError

    return (DatabaseError, FileExistsError, FileNotFoundError, IsADirectoryError, PermissionError,
            pickle.UnpicklingError, zipfile.BadZipFile, EOFError)


def cmd_run(args: argparse.Namespace) -> int:
    """Run one experiment in this process and print its accuracy row."""
    from ..experiment.run import run_experiment

    cfg = _run_config(args)
    logger = None
    if args.track:
        from ..orchestration.standalone import open_standalone_run

        logger = open_standalone_run(cfg, _params_file(args.params), tracking_uri=args.tracking_uri,
                                     launcher="run")
    try:
        result = run_experiment(cfg, logger=logger, progress=True)
    except KeyboardInterrupt:
        if logger is not None:
            logger.close("KILLED")
        raise
    except _input_errors() as err:
        if logger is not None:
            logger.close("FAILED")
        _error("run", f"{type(err).__name__}: {err}")
        return EXIT_USAGE
    except Exception:
        if logger is not None:
            logger.close("FAILED")
        raise
    if logger is not None:
        logger.close("FINISHED")
        print(f"MLflow run {logger.run_id} in experiment '{cfg['grid']}' ({logger.tracking_uri})")
    else:
        print(f"not logged to MLflow (add --track to log it as a run of experiment '{cfg['grid']}')")
    print(_accuracy_table(cfg, result.accuracy_by_rate))
    if getattr(result, "faults", None) is not None:
        from ..faults.protocol import format_fault_table

        print(format_fault_table(result.faults))
        print(f"fault protocol: {result.seconds['faults']:.1f} s")
    return EXIT_OK
