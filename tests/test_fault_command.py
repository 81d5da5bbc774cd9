"""``python -m robustemg faults --run-id ID``: the fault protocol of a finished, tracked run."""

import pandas as pd
import pytest
import yaml

from robustemg.cli import main
from robustemg.core.paths import repo_root
from robustemg.experiment.tracking import make_client


@pytest.mark.slow
def test_faults_command_logs_into_a_finished_run(tmp_path, capsys, sqlite_store):
    settings = yaml.safe_load((repo_root() / "params" / "smoke.yaml").read_text())
    settings["data"]["folder"] = str(tmp_path / "data")
    grid_file = tmp_path / "smoke.yaml"
    grid_file.write_text(yaml.safe_dump(settings, sort_keys=False))
    uri = sqlite_store(tmp_path / "mlflow.db")
    run = ["run", "--model", "cnn3d", "--augmentation", "0", "--subject", "1", "--params", str(grid_file),
           "--track", "--tracking-uri", uri, "--set", "train.epochs=1"]
    assert main(run) == 0
    client = make_client(uri)
    (experiment,) = [e for e in client.search_experiments() if e.name == settings["name"]]
    (finished,) = client.search_runs([experiment.experiment_id], "attributes.status = 'FINISHED'")
    run_id = finished.info.run_id
    capsys.readouterr()

    assert main(["faults", "--run-id", run_id, "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"cnn3d augmentation 0 subject 1 (run {run_id})")
    logged = client.get_run(run_id)
    assert any(name.startswith("fault_powerline_") for name in logged.data.metrics)
    artifacts = {a.path for a in client.list_artifacts(run_id, "faults")}
    assert "faults/per_mask.csv" in artifacts
    # The smoke subject is synthetic and differential: faults act at its simulated contacts,
    # so a flat contact (which the derivation alone reduces to a DC step) is caught.
    detection = pd.read_csv(client.download_artifacts(run_id, "faults/detection.csv", str(tmp_path)))
    assert detection[detection["fault"] == "flat"]["tp"].sum() > 0

    assert main(["faults", "--run-id", "0" * 32, "--tracking-uri", uri]) == 2
    assert "no such run" in capsys.readouterr().err
