"""Parameter files: validation names the file and key, overrides, hashing, the shipped grids."""

from pathlib import Path

import pytest

from robustemg.experiment.config import (
    ConfigError,
    RunKey,
    apply_overrides,
    config_hash,
    load_grid,
    load_run_config,
)

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "grid.yaml"
    path.write_text(text)
    return path


GOOD = """
name: t
grid: {model: [cnn3d, capsnet3d], augmentation: [0, 0.5, combined], subject: [1, 2]}
data: {synthetic: {n_gestures: 4}}
train: {epochs: 2, lr: 1}
"""


def test_grid_expands_model_major_and_normalises_values(tmp_path):
    grid = load_grid(write(tmp_path, GOOD))
    assert grid.name == "t" and len(grid) == 2 * 3 * 2
    assert grid.runs[0] == RunKey("cnn3d", "0", 1)
    assert grid.runs[-1] == RunKey("capsnet3d", "combined", 2)
    assert [r.augmentation for r in grid.runs[:6:2]] == ["0", "0.5", "combined"]
    cfg = grid.run_config(grid.runs[3])
    assert cfg["model"] == "cnn3d" and cfg["augmentation"] == "0.5" and cfg["subject"] == 2
    # int written for a float setting is stored as float, so equal settings hash equally
    assert cfg["train"]["lr"] == 1.0 and isinstance(cfg["train"]["lr"], float)
    assert cfg["data"]["synthetic"] == {"n_gestures": 4}
    assert cfg["train"]["batch_size"] == 32  # default filled in


def test_only_filters_axes_and_rejects_non_matching(tmp_path):
    path = write(tmp_path, GOOD)
    grid = load_grid(path, only={"model": ["capsnet3d"], "subject": ["2"], "augmentation": ["0.5"]})
    assert grid.runs == [RunKey("capsnet3d", "0.5", 2)]
    with pytest.raises(ConfigError, match="matches none"):
        load_grid(path, only={"subject": ["7"]})
    with pytest.raises(ConfigError, match="unknown axis"):
        load_grid(path, only={"seed": ["1"]})


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        (GOOD + "trian: {epochs: 1}\n", r"unknown top-level key.*trian.*valid keys"),
        (GOOD.replace("epochs: 2", "epochz: 2"), r"unknown key 'train.epochz'; valid keys: mode, epochs"),
        (GOOD.replace("epochs: 2", "epochs: two"), r"'train.epochs' = 'two': expected int"),
        (GOOD.replace("epochs: 2", "epochs: 0"), r"'train.epochs' = 0: expected a value > 0"),
        (GOOD.replace("epochs: 2", "epochs: true"), r"'train.epochs' = True"),
        (GOOD.replace("[cnn3d, capsnet3d]", "[cnn3d, resnet]"), r"'grid.model' has \['resnet'\]"),
        (GOOD.replace("combined]", "0.3]"), r"'grid.augmentation' has \['0.3'\]"),
        (GOOD.replace("subject: [1, 2]", "subject: [0]"), r"'grid.subject'"),
        (GOOD.replace("subject: [1, 2]", ""), r"'grid.subject' is missing"),
        (GOOD + "preprocess: {train_repetitions: [1, 2], test_repetitions: [2, 5]}\n", r"in both"),
        (GOOD + "preprocess: {low_hz: 600}\n", r"low_hz.*below"),
        (GOOD + "evaluate: {rates: [0.1, 0.5]}\n", r"includes 0"),
        (GOOD.replace("lr: 1", "patience: 3"), r"patience' needs"),
        (GOOD + "augment: {mask_grids: both}\n", r"one of \['shared', 'independent'\]"),
        (GOOD + "preprocess: {notch_hz: -60}\n", r"'preprocess.notch_hz' = -60.0: expected a value > 0"),
        (GOOD + "preprocess: {notch_hz: mains}\n", r"'preprocess.notch_hz' = 'mains': expected int or float"),
        ("grid: [1, 2]\n", r"'grid' section missing"),
        ("- a\n- b\n", r"expected a mapping"),
        ("grid: {model: [cnn3d\n", r"not valid YAML"),
    ],
)
def test_bad_files_fail_naming_file_and_key(tmp_path, text, pattern):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=pattern) as err:
        load_grid(path)
    if "expected a mapping" not in pattern and "not valid YAML" not in pattern:
        assert str(path) in str(err.value) or "--only" in str(err.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="not found") as err:
        load_grid(tmp_path / "nope.yaml")
    assert "nope.yaml" in str(err.value)


def test_database_source_needs_a_folder(tmp_path, monkeypatch):
    monkeypatch.delenv("ROBUSTEMG_DATA", raising=False)
    path = write(tmp_path, GOOD.replace("data: {synthetic: {n_gestures: 4}}", "data: {source: database}"))
    with pytest.raises(ConfigError, match="ROBUSTEMG_DATA"):
        load_grid(path)
    monkeypatch.setenv("ROBUSTEMG_DATA", str(tmp_path))
    assert len(load_grid(path)) == 12


def test_overrides_parse_strings_revalidate_and_reject_unknown(tmp_path):
    cfg = load_run_config(write(tmp_path, GOOD), model="cnn3d", augmentation="0", subject=3)
    out = apply_overrides(cfg, {"train.epochs": "5", "data.synthetic.fs": 1024, "train.lr_decay": "0.9"})
    assert out["train"]["epochs"] == 5 and out["train"]["lr_decay"] == 0.9
    assert out["data"]["synthetic"] == {"n_gestures": 4, "fs": 1024}
    assert cfg["train"]["epochs"] == 2, "overrides must not mutate their input"
    with pytest.raises(ConfigError, match="valid keys here: mode, epochs"):
        apply_overrides(cfg, {"train.epoch": 1})
    with pytest.raises(ConfigError, match="unknown key 'trian'"):
        apply_overrides(cfg, {"trian.epochs": 1})
    with pytest.raises(ConfigError, match="expected a value > 0"):
        apply_overrides(cfg, {"train.batch_size": "-4"})
    with pytest.raises(ConfigError, match="augmentation '0.3'"):
        load_run_config(write(tmp_path, GOOD), model="cnn3d", augmentation="0.3", subject=1)


def test_hash_is_stable_and_sensitive(tmp_path):
    grid = load_grid(write(tmp_path, GOOD))
    a = grid.run_config(grid.runs[0])
    b = dict(reversed(list(grid.run_config(grid.runs[0]).items())))
    assert config_hash(a) == config_hash(b)
    assert config_hash(a) != config_hash(grid.run_config(grid.runs[1]))
    assert config_hash(a) != config_hash(apply_overrides(a, {"train.epochs": 3}))
    assert len(config_hash(a)) == 16


def test_shipped_grid_files_validate(monkeypatch, tmp_path):
    monkeypatch.setenv("ROBUSTEMG_DATA", str(tmp_path))
    sizes = {p.stem: len(load_grid(p)) for p in sorted((REPO / "params").glob("*.yaml"))}
    assert sizes["demo"] == 3 * 7  # cnn3d, capsnet3d, lda x the paper's 6 augmentations and faults+combined
    assert sizes["paper"] == 19 * 3 * 6
    assert 5 not in load_grid(REPO / "params" / "paper.yaml").axes["subject"]
    assert sizes["smoke"] >= 2


def test_per_model_sections_override_the_shared_settings(tmp_path):
    text = GOOD + "per_model: {cnn3d: {train: {mode: windows, batch_size: 64}}}\n"
    grid = load_grid(write(tmp_path, text))
    cnn = grid.run_config(RunKey("cnn3d", "0", 1))
    caps = grid.run_config(RunKey("capsnet3d", "0", 1))
    assert (cnn["train"]["mode"], cnn["train"]["batch_size"]) == ("windows", 64)
    assert cnn["train"]["epochs"] == 2 and cnn["train"]["lr"] == 1.0  # the shared settings stay
    assert (caps["train"]["mode"], caps["train"]["batch_size"]) == ("sequence", 32)
    shared = load_grid(write(tmp_path, GOOD)).run_config(RunKey("cnn3d", "0", 1))
    assert config_hash(cnn) != config_hash(shared), "a per-model setting must change the run's hash"
    assert config_hash(caps) == config_hash(load_grid(write(tmp_path, GOOD)).run_config(RunKey("capsnet3d", "0", 1)))
    for bad, pattern in [
        ("per_model: {resnet: {train: {epochs: 1}}}", r"per_model.resnet"),
        ("per_model: {cnn3d: {train: {epochz: 1}}}", r"per_model.cnn3d: unknown key 'train.epochz'"),
        ("per_model: {cnn3d: {train: {mode: frames}}}", r"per_model.cnn3d.*'train.mode'"),
        ("per_model: {cnn3d: {trian: {mode: windows}}}", r"unknown key 'trian'"),
    ]:
        with pytest.raises(ConfigError, match=pattern):
            load_grid(write(tmp_path, GOOD + bad + "\n"))


def test_notch_defaults_off_and_is_passed_as_a_number(tmp_path):
    cfg = load_grid(write(tmp_path, GOOD)).run_config(RunKey("cnn3d", "0", 1))
    assert cfg["preprocess"]["notch_hz"] is None and cfg["preprocess"]["notch_q"] == 30.0
    on = load_grid(write(tmp_path, GOOD + "preprocess: {notch_hz: 60}\n")).run_config(RunKey("cnn3d", "0", 1))
    assert on["preprocess"]["notch_hz"] == 60.0 and config_hash(on) != config_hash(cfg)
