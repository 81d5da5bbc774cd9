"""The ``stream`` subcommand.

``stream (--run ID|runs:/ID | --model-state PATH) [--params FILE] [--subject N] [--speed 1.0] ...``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, cast

from robustemg.cli.common import (
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    _error,
    parse_assignments,
    subcommand,
)
from robustemg.cli.run import _input_errors, _params_file, _subject_number


@subcommand
def add_stream(subparsers: Any) -> None:
    """``stream (--run ID|runs:/ID | --model-state PATH) [--params FILE] [--subject N] [--speed 1.0] ...``."""
    p = subparsers.add_parser(
        "stream",
        help="replay test recordings through the real-time decoder; latency and decisions",
        description="Load a trained model, replay the subject's raw test segments chunk by chunk "
        "through robustemg.realtime.StreamingDecoder (causal filter, cached trunk) and print the "
        "latency of each step and the decisions. Give a run (--run ID or runs:/ID): its model, "
        "settings, subject and weights come from MLflow. Or give a saved model file with "
        "--model-state and the grid file of its data (--params). Every model the grid trains "
        "streams, the LDA included (its features over the newest window).",
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--run", "--run-id", dest="run", metavar="ID|runs:/ID",
                       help="a training run: its id or a runs:/<id>[/path to the saved model] URI")
    which.add_argument("--model-state", metavar="PATH",
                       help="a saved model (robustemg.models.save_model), an LDA's .npz or a bare state_dict (.pt)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI of --run (same precedence as for grid)")
    p.add_argument("--params", help="with --model-state: grid file the model was trained with "
                   "(default params/demo.yaml)")
    p.add_argument("--model", help="with a bare state_dict: cnn3d, capsnet3d or lda (a saved model names itself)")
    p.add_argument("--subject", type=_subject_number,
                   help="subject whose test repetitions to replay (default: the run's, else 1)")
    p.add_argument("--speed", type=float, default=1.0, help="1 = real time, 0 = as fast as possible")
    p.add_argument("--segments", type=int, help="replay only the first N test segments")
    p.add_argument("--vote-steps", type=int, default=10, help="steps in the majority decision")
    p.add_argument("--offset", default="center", help="patch offset ROW,COL (default center)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides",
                   help="with --model-state: override a setting of the grid file; repeatable")
    f = p.add_argument_group(
        "a contact fault mid-stream",
        "Inject a fault (robustemg.faults.injection) into the raw test segments from --fault-at on, "
        "fit the quality monitor on the raw training segments, and print the detection latency per "
        "electrode, the majority decisions before and after the fault with and without mitigation "
        "(and with the faulty electrodes zeroed from the onset: the paper's dropout) and the step times.")
    f.add_argument("--fault", metavar="TYPE", help="a registered fault type (flat, powerline, saturation, "
                   "motion, intermittent, ...)")
    f.add_argument("--fault-at", type=float, metavar="SECONDS",
                   help="onset in each replayed segment, seconds from its first sample (default: the middle "
                   "of the labelled part)")
    f.add_argument("--fault-electrodes", metavar="RATE|LIST", default="0.25",
                   help="a share of the decoded patch's electrodes (0.25: the paper's test mask at that rate) "
                   "or a list GRID:ROW:COL,... (0-based, anywhere on the array); default 0.25")
    f.add_argument("--mitigation", choices=["zero", "interpolate", "none"], default="zero",
                   help="what the decoder does with the electrodes its monitor flags (default zero)")
    f.add_argument("--fault-seed", type=int, default=0, help="seed of the fault's parameters and mask")
    p.set_defaults(func=cmd_stream)


def _stream_model(args: argparse.Namespace) -> tuple[dict, Any, str]:
    """(config, model builder, where the model came from) for ``stream``.

    The builder takes the run's data (:class:`robustemg.experiment.run.RunData`) and returns
    the model with its weights: a saved model (a run's ``model/model.pt`` or a file of
    :func:`robustemg.models.save_model`) rebuilds itself from its name and
    hyper-parameters; a bare state_dict needs ``--model`` and the grid file.
    """
    import torch

    from ..experiment.config import load_run_config
    from ..models import load_model
    from ..models.saved import model_from_payload

    if args.run is not None:
        from ..experiment.tracking import make_client, resolve_tracking_uri
        from ..orchestration.run_lookup import get_run, parse_run_reference, run_config

        if args.params or args.model or args.overrides:
            raise UsageError("--params, --model, --set: only with --model-state (a run brings its own settings)")
        run_id, artifact = parse_run_reference(args.run)
        uri = resolve_tracking_uri(args.tracking_uri)
        cfg = run_config(get_run(make_client(uri), run_id, uri))
        if args.subject is not None:
            cfg["subject"] = args.subject
        try:
            model = load_model(f"runs:/{run_id}/{artifact}", tracking_uri=uri)
        except ValueError as err:
            raise UsageError(str(err)) from None
        source = f"run {run_id} ({cfg['model']}-aug{cfg['augmentation']}, grid '{cfg['grid']}')"
        return cfg, lambda run: model, source
    path = Path(args.model_state)
    if not path.is_file():
        raise UsageError(f"--model-state {args.model_state}: file not found")
    source = str(path)
    saved = None
    if path.suffix == ".npz":  # an LDA's numpy.savez file (LDADecoder.save_npz)
        saved = load_model(path)
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises UnpicklingError, RuntimeError, EOFError for bad files
            first = str(err).split(". ")[0].splitlines()[0] if str(err).strip() else ""
            raise UsageError(f"{path}: not a saved model or a state_dict saved with torch.save "
                             f"({type(err).__name__}: {_clip(first)})") from err
        if isinstance(state, dict) and "format" in state:
            try:
                saved = model_from_payload(state, source)
            except ValueError as err:
                raise UsageError(str(err)) from None
        elif not isinstance(state, dict) or not all(hasattr(v, "shape") for v in state.values()):
            raise UsageError(f"{path}: expected a saved model or a state_dict (a mapping of parameter "
                             f"names to tensors), found {type(state).__name__}")
    if saved is not None:
        if args.model and args.model != saved.name:
            raise UsageError(f"--model {args.model}: {path} holds a {saved.name} model")
        name = saved.name
    elif args.model:
        name = args.model
    else:
        raise UsageError(f"{path}: a bare state_dict does not say which model it is: give --model "
                         "(cnn3d, capsnet3d, lda), or save the model with robustemg.models.save_model")
    cfg = load_run_config(
        _params_file(args.params), model=name, augmentation="0", subject=args.subject or 1,
        overrides=parse_assignments(args.overrides, option="--set"),
    )
    if saved is not None:
        return cfg, lambda run: saved, source

    def build(run: Any) -> Any:
        from ..experiment.run import make_model

        model = make_model(cfg, run)
        _load_weights(model, state, source)
        return model

    return cfg, build, source


def _clip(text: str, limit: int = 160) -> str:
    """One error detail kept to a readable length (state_dict key lists run to pages)."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _load_weights(model: Any, state: dict, source: str) -> None:
    """Load ``state`` into ``model``; a mismatch is bad input, named in one line."""
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        detail = lines[1] if len(lines) > 1 else (lines[0] if lines else "")
        patch = getattr(model, "patch", None)
        shape = (f"n_grids={model.n_grids}, patch {patch[0]}x{patch[1]} ('augment.patch'), "
                 if patch is not None else "")
        raise UsageError(
            f"{source}: the weights do not fit a {type(model).__name__} built with these settings "
            f"({shape}{_clip(detail)}); give the grid file and --set values the model was trained with "
            "(the same data source, array and patch), or use --run"
        ) from err


def cmd_stream(args: argparse.Namespace) -> int:
    """Replay a subject's test segments through the streaming decoder and print the figures."""
    try:
        return _stream(args)
    except _input_errors() as err:
        _error("stream", f"{type(err).__name__}: {err}")
        return EXIT_USAGE


def _stream(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from ..experiment.run import load_run_data
    from ..realtime import StreamingDecoder, replay

    cfg, build_model, source = _stream_model(args)
    # cast: a (row, col) pair as the help says; StreamingDecoder's resolve_offsets checks it is one.
    offset = args.offset if args.offset in ("center", "centre") else cast(tuple[int, int], tuple(
        int(v) for v in args.offset.split(",")
    ))
    torch.set_num_threads(args.threads)
    name = cfg["model"]
    run = load_run_data(cfg, keep_segments=True)  # the raw test segments are replayed
    segments = run.segments
    assert segments is not None  # keep_segments=True loads them
    model = build_model(run)
    pre = cfg["preprocess"]
    decoder = StreamingDecoder(
        model, fs=segments.fs, mean=run.prepared.mean, std=run.prepared.std, offset=offset,
        low_hz=pre["low_hz"], high_hz=pre["high_hz"], order=pre["order"],
        window_samples=run.window_samples, step_samples=run.step_samples,
    )
    test = segments.select(np.flatnonzero(np.isin(segments.repetition, pre["test_repetitions"])))
    if args.segments:
        test = test.select(np.arange(min(args.segments, test.n_segments)))
    period_ms = 1e3 * run.step_samples / segments.fs
    print(f"{name} from {source}; subject {cfg['subject']}: {test.n_segments} raw test "
          f"segments of {test.n_samples} samples at {segments.fs:g} Hz; window "
          f"{run.window_samples}, step {run.step_samples} ({period_ms:.2f} ms); speed {args.speed:g}")
    if args.fault is not None:
        return _stream_fault(args, cfg, run, model, decoder, test)
    if args.fault_at is not None:
        raise UsageError("--fault-at: only with --fault TYPE")
    report = replay(decoder, test, speed=args.speed, vote_steps=args.vote_steps)
    for row in report.segments.itertuples():
        print(f"  segment {row.segment:3d}  gesture {row.gesture + 1:2d} rep {row.repetition}  "
              f"decision {row.decision + 1:2d} {'ok' if row.correct else '--'}  "
              f"step accuracy {row.step_accuracy:6.1%} over {row.n_steps} steps")
    q = report.percentiles()
    print(f"latency per step (ms): p50 {q['p50']:.2f}  p90 {q['p90']:.2f}  p99 {q['p99']:.2f}  "
          f"max {q['max']:.2f} over {report.step_ms.size} steps (budget {period_ms:.2f} ms; "
          f"{report.late_steps} late)")
    print(f"decisions (majority of the last {args.vote_steps} steps): "
          f"{report.segments['correct'].mean():.1%} correct; per-step accuracy "
          f"{report.segments['step_accuracy'].mean():.1%}")
    return EXIT_OK


def _fault_mask(spec: str, decoder: Any, seed: int) -> Any:
    """The faulty electrodes (n_grids, rows, cols) of ``--fault-electrodes``: a rate or a list."""
    import numpy as np

    from ..augmentation.masks import make_mask_banks

    grid = decoder._pre.grid
    mask = np.zeros((decoder.n_grids, *grid), dtype=bool)
    if ":" not in spec:
        try:
            rate = float(spec)
        except ValueError:
            raise UsageError(f"--fault-electrodes {spec}: expected a rate in (0, 1) or GRID:ROW:COL,...") from None
        if not 0 < rate < 1:
            raise UsageError(f"--fault-electrodes {spec}: expected a rate in (0, 1)")
        banks = make_mask_banks([rate], n_train=1, n_test=1, seed=seed, n_grids=decoder.n_grids,
                                size=decoder.patch)
        patch = np.broadcast_to(np.asarray(banks.test[rate][0], dtype=bool), (decoder.n_grids, *decoder.patch))
        r, c = decoder.offset
        mask[:, r : r + decoder.patch[0], c : c + decoder.patch[1]] = patch
        return mask
    for item in spec.split(","):
        try:
            g, r, c = (int(v) for v in item.split(":"))
        except ValueError:
            raise UsageError(f"--fault-electrodes: {item!r}: expected GRID:ROW:COL (integers)") from None
        if not (0 <= g < decoder.n_grids and 0 <= r < grid[0] and 0 <= c < grid[1]):
            raise UsageError(f"--fault-electrodes: {item!r}: expected grid < {decoder.n_grids}, row < {grid[0]}, "
                             f"col < {grid[1]} (0-based)")
        mask[g, r, c] = True
    return mask


def _stream_fault(args: argparse.Namespace, cfg: dict, run: Any, model: Any, plain: Any, test: Any) -> int:
    """``stream --fault``: the fault mid-stream, with and without the monitor's mitigation."""
    import numpy as np

    from ..faults.injection import FaultRanges, check_fault_type, inject_fault
    from ..faults.protocol import raw_test_contacts, recording_derivation
    from ..faults.quality import QualityMonitor, QualityThresholds
    from ..realtime import StreamingDecoder
    from ..realtime.fault_replay import OracleMask, replay_fault
    from ..sources import get_source

    try:
        check_fault_type(args.fault, "--fault")
    except ValueError as err:
        raise UsageError(str(err)) from None
    fs = run.segments.fs
    onset_s = args.fault_at if args.fault_at is not None else (
        (test.context_samples + test.labelled_samples / 2) / fs)
    onset = int(round(onset_s * fs))
    if not 0 < onset < test.context_samples + test.labelled_samples:
        raise UsageError(f"--fault-at {onset_s:g}: expected within the labelled part's end "
                         f"({(test.context_samples + test.labelled_samples) / fs:g} s)")
    mask = _fault_mask(args.fault_electrodes, plain, args.fault_seed)
    pre, data = cfg["preprocess"], cfg["data"]
    source = get_source(data["source"])
    train_reps, _ = source.splits(data, int(cfg["subject"]), pre)
    train = run.segments.select_repetitions(train_reps)
    f = cfg.get("faults", {}) or {}
    thresholds = QualityThresholds.from_dict(f.get("detector"), name="faults.detector")
    monitor = QualityMonitor(fs, thresholds).fit(train.emg)
    derivation = recording_derivation(cfg) if "faults" in cfg else None
    contacts = None
    if derivation is not None:
        # The source's contacts come for its whole test split (--segments replays the first ones).
        full = run.segments.select(np.flatnonzero(np.isin(run.segments.repetition, pre["test_repetitions"])))
        contacts = raw_test_contacts(cfg, run.path, full)
        contacts = None if contacts is None else contacts[: test.n_segments]
    faulted = inject_fault(test.emg, args.fault, mask, fs=fs, seed=args.fault_seed,
                           ranges=FaultRanges.from_dict(f.get("ranges"), name="faults.ranges"),
                           derivation=derivation, contacts=contacts)
    stream = np.array(test.emg, dtype=np.float64)
    stream[:, :, onset:] = faulted.emg[:, :, onset:]
    common = dict(fs=fs, mean=run.prepared.mean, std=run.prepared.std, offset=plain.offset,
                  low_hz=pre["low_hz"], high_hz=pre["high_hz"], order=pre["order"],
                  window_samples=run.window_samples, step_samples=run.step_samples)
    with_monitor = StreamingDecoder(model, **common, quality=monitor, mitigation=args.mitigation)
    oracle = StreamingDecoder(model, **common, quality=monitor, mitigation="zero")
    oracle.quality = OracleMask(faulted.affected, onset)
    decoders = {f"monitor + {args.mitigation}": with_monitor, "no monitor": plain,
                "zero dropout (true electrodes)": oracle}
    r0, c0 = plain.offset
    in_patch = int(mask[:, r0 : r0 + plain.patch[0], c0 : c0 + plain.patch[1]].sum())
    print(f"fault {args.fault} from {onset / fs:.3f} s on {int(mask.sum())} electrode(s) ({in_patch} in the decoded "
          f"patch; {int(faulted.affected.sum())} channels affected); monitor fitted on {train.n_segments} raw "
          f"training segments (mains {monitor.mains_hz_:g} Hz, window {monitor.window_samples} samples, "
          f"{len(monitor.bad_at_fit_)} bad at fit)")
    result = replay_fault(decoders, test, stream, faulted.affected, onset, vote_steps=args.vote_steps)
    lat = result.latency_ms
    print("detection latency per electrode (ms from the onset to the step that flagged it):")
    for (g, r, c), rows in lat.groupby(["grid", "row", "col"], sort=True):
        found = rows["latency_ms"].dropna()
        crit = rows["criterion"][rows["criterion"] != ""]
        what = crit.value_counts().index[0] if len(crit) else "-"
        span = (f"median {found.median():6.1f}  min {found.min():6.1f}  max {found.max():6.1f}"
                if len(found) else "never flagged")
        print(f"  grid {g} row {r} col {c}: flagged in {len(found)}/{len(rows)} segments  {span}  ({what})")
    found = lat["latency_ms"].dropna()
    if len(found):
        print(f"  all: median {found.median():.1f} ms over {len(found)} of {len(lat)} (electrode, segment)")
    acc = result.accuracy()
    print(f"decisions (majority of the last {args.vote_steps} steps) over {test.n_segments} segments:")
    for name, row in acc.iterrows():
        print(f"  {name:32s} before the fault {row['correct_before']:6.1%}   after {row['correct_after']:6.1%}")
    print("latency per step (ms):")
    period_ms = 1e3 * run.step_samples / fs
    for name in decoders:
        q = result.percentiles(name)
        print(f"  {name:32s} p50 {q['p50']:.2f}  p90 {q['p90']:.2f}  p99 {q['p99']:.2f}  max {q['max']:.2f} "
              f"(budget {period_ms:.2f} ms)")
    return EXIT_OK
