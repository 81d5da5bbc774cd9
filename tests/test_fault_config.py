"""The grid file's faults: section is validated like every other section."""

import pytest

from robustemg.experiment.config import ConfigError, load_grid


def write(tmp_path, faults: str):
    path = tmp_path / "g.yaml"
    path.write_text("grid: {model: [cnn3d], augmentation: ['0'], subject: [1]}\n" + faults)
    return path


def test_the_demo_section_loads_and_defaults_are_off(tmp_path):
    grid = load_grid(write(tmp_path, "faults: {enabled: true, rates: [0.25], n_masks: 2}\n"))
    assert grid.settings["faults"]["enabled"] and grid.settings["faults"]["n_masks"] == 2
    assert load_grid(write(tmp_path, "")).settings["faults"]["enabled"] is False


@pytest.mark.parametrize("section,match", [
    ("faults: {types: [zero, hum]}", "'faults.types'"),
    ("faults: {handlings: [ignore]}", "'faults.handlings'"),
    ("faults: {rates: [0.3]}", "'faults.rates'.*no test masks"),
    ("faults: {ranges: {powerline_mv: [5, 0.1]}}", "powerline_mv=.*upside down"),
    ("faults: {detector: {treshold: 2}}", "'faults.detector': unknown key"),
    ("faults: {hum: 1}", "unknown key 'faults.hum'"),
    ("faults: {n_masks: 0}", "'faults.n_masks'"),
])
def test_bad_fault_settings_name_the_key(tmp_path, section, match):
    with pytest.raises(ConfigError, match=match):
        load_grid(write(tmp_path, section + "\n"))
