"""bench/gpu_check.py --tiny: the GPU readiness script runs on the CPU and prints its table."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # a subprocess that times training and the protocol
def test_gpu_check_tiny_prints_its_table():
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    done = subprocess.run(
        [sys.executable, str(REPO / "bench" / "gpu_check.py"), "--tiny"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = done.stdout
    assert "| check | model | what | result |" in out
    for model in ("cnn3d", "capsnet3d"):
        exact = re.search(rf"\| exact \| {model} \| .* max rel diff ([0-9.e+-]+), predictions equal ([0-9.]+)%", out)
        assert exact, out
        assert float(exact.group(1)) < 1e-5 and float(exact.group(2)) == 100.0
        for mode in ("windows", "span4", "sequence"):
            assert re.search(rf"\| train \| {model} \| {mode}, batch \d+ .*windows/s", out), out
        assert re.search(rf"\| memory \| {model} \| .* \| \d+ \([0-9.]+ GiB peak\)", out), out
        assert re.search(rf"\| protocol \| {model} \| .* \| [0-9.,]+ h", out), out
    assert re.search(r"\| grid \| both \| whole paper grid on this device \| [0-9.,]+ h", out), out
