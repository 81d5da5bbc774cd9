"""Peak memory of ``load_subject`` on a database-sized file, against the bytes it returns.

Writes a synthetic subject as long as a real one (66 movements x 5 repetitions
x 10 s at 2048 Hz, float64: about 7 GB) block by block into a temporary
folder, then loads it in fresh subprocesses and reports

* the peak resident memory (``ru_maxrss``) above the process's resident size
  just before loading (HDF5's own buffers included; an upper bound, since
  the peak could date from the imports), and
* the peak of Python/numpy allocations (``tracemalloc``),

next to the returned arrays and the label vectors the loader must read whole.
The file is deleted afterwards unless ``--keep``.

Usage::

    .venv/bin/python bench/bench_loader_memory.py [--folder /tmp] [--keep] [--path FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MIB = 1 << 20

# Run in a subprocess so the figures are not polluted by the writer's memory.
_MEASURE = r"""
import json, resource, sys, time, tracemalloc, warnings
import psutil
from robustemg.data import load_subject
path, context_s, trace = sys.argv[1], float(sys.argv[2]), sys.argv[3] == "1"
proc = psutil.Process()
rss_before = proc.memory_info().rss
if trace:
    tracemalloc.start()
t0 = time.perf_counter()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    seg = load_subject(path, context_s=context_s)
seconds = time.perf_counter() - t0
traced = tracemalloc.get_traced_memory()[1] if trace else None
max_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({
    "seconds": seconds,
    "rss_peak_over_start": max_after - rss_before,
    "traced_peak": traced,
    "returned": seg.emg.nbytes + seg.gesture.nbytes + seg.repetition.nbytes,
    "shape": list(seg.emg.shape),
    "notes": len(seg.skipped),
    "warnings": len(caught),
}))
"""


def measure(path: Path, context_s: float, trace: bool) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _MEASURE, str(path), str(context_s), "1" if trace else "0"],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--folder", default="/tmp", help="where to write the temporary file")
    parser.add_argument("--path", help="measure this existing file instead of writing one")
    parser.add_argument("--keep", action="store_true", help="keep the written file")
    parser.add_argument("--movement-s", type=float, default=5.0)
    parser.add_argument("--rest-s", type=float, default=5.0)
    args = parser.parse_args(argv)

    from robustemg.data.loader import LABEL_VARIABLES
    from robustemg.simulation.synthetic import write_subject_file

    tmpdir = None
    if args.path:
        path = Path(args.path)
    else:
        tmpdir = tempfile.mkdtemp(prefix="robustemg-bench-", dir=args.folder)
        path = Path(tmpdir) / "s1.mat"
        t0 = time.perf_counter()
        # 65 gestures + the database's repeated movement = 66 movements x 5 repetitions.
        write_subject_file(
            path,
            0,
            dtype="float64",
            movement_s=args.movement_s,
            rest_s=args.rest_s,
            repeat_gesture=1,
        )
        print(
            f"wrote {path} ({path.stat().st_size / 1e9:.2f} GB) in {time.perf_counter() - t0:.0f} s"
        )
    try:
        import h5py

        with h5py.File(path, "r") as f:
            n_samples = f[LABEL_VARIABLES["adjusted"][0]].shape[1]
            emg_bytes = sum(f[name].nbytes for name in ("emg_extensors", "emg_flexors"))
        labels_bytes = 2 * n_samples * 8  # class + repetition vectors, float64, read whole
        print(
            f"file: {n_samples} samples ({n_samples / 2048:.0f} s at 2048 Hz), signals {emg_bytes / 1e9:.2f} GB"
        )
        for context_s in (0.0, 0.25):
            plain = measure(path, context_s, trace=False)
            traced = measure(path, context_s, trace=True)
            budget = plain["returned"] + labels_bytes
            print(
                f"context_s={context_s}: {plain['shape']} in {plain['seconds']:.1f} s; "
                f"returned {plain['returned'] / MIB:.0f} MiB + label vectors {labels_bytes / MIB:.0f} MiB "
                f"= {budget / MIB:.0f} MiB; peak RSS +{plain['rss_peak_over_start'] / MIB:.0f} MiB "
                f"({plain['rss_peak_over_start'] / budget:.2f}x); "
                f"tracemalloc peak {traced['traced_peak'] / MIB:.0f} MiB ({traced['traced_peak'] / budget:.2f}x); "
                f"{plain['notes']} notes"
            )
    finally:
        if tmpdir and not args.keep:
            path.unlink(missing_ok=True)
            Path(tmpdir).rmdir()
            print(f"deleted {path}")


if __name__ == "__main__":
    main()
