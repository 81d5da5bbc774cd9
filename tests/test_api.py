"""The package's face: every exported name resolves, lazily, and docs/api.md's example runs."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import robustemg

API_DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def api_snippet() -> str:
    """The one ``python`` block of docs/api.md."""
    blocks = re.findall(r"```python\n(.*?)```", API_DOC.read_text(), flags=re.S)
    assert len(blocks) == 1, f"{API_DOC}: expected one python block, found {len(blocks)}"
    return blocks[0]


def test_every_exported_name_resolves_to_its_defining_module():
    for name, module in robustemg._EXPORTS.items():
        value = getattr(robustemg, name)
        assert name in robustemg.__all__ and name in dir(robustemg)
        defined_in = getattr(value, "__module__", None)
        if defined_in is not None and not isinstance(value, int | float | tuple):
            assert defined_in == module or module.startswith(defined_in), (name, defined_in, module)


def test_unknown_name_raises_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        robustemg.not_a_name  # noqa: B018


@pytest.mark.slow  # a fresh interpreter
def test_import_robustemg_loads_no_stage_and_no_torch():
    code = "import sys, robustemg; print(sorted(m for m in sys.modules if m.startswith(('robustemg', 'torch'))))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert loaded.strip() == "['robustemg']", loaded


def test_api_doc_example_runs_arrays_to_protocol(capsys):
    namespace: dict = {}
    exec(compile(api_snippet(), str(API_DOC), "exec"), namespace)
    result = namespace["result"]
    assert sorted(result.accuracy_by_rate) == sorted(robustemg.TEST_RATES)
    # Gestures differ by a unit offset of every sample: the briefly trained CNN is far above chance (1/3).
    assert result.accuracy_by_rate[0.0] > 0.9
    assert set(result.per_mask["rate"]) == set(robustemg.TEST_RATES)
    out = capsys.readouterr().out
    assert "{0.0: " in out and "rank_biserial" in out  # the accuracies and the statistics table
