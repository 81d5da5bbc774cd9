"""One decoder protocol: the LDA through the networks' methods, saved models, exception safety.

- The LDA scored by :func:`robustemg.evaluation.protocol.evaluate_dropout` (its ``masked_scorer``)
  gives the accuracies of the LDA protocol at commit b3e0f82 (pinned counts) and of
  the window-by-window reference.
- :func:`robustemg.models.load_model` rebuilds each of the three models from a file
  and from a ``runs:/`` URI.
- The protocols restore the model's mode and close their bars when the model raises.
- The streaming decoder takes the LDA (features over the newest window).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from reference import evaluate_dropout_reference
from robustemg.augmentation.masks import make_mask_banks
from robustemg.core.names import MODEL_NAMES
from robustemg.core.paths import repo_root
from robustemg.data import Segments
from robustemg.evaluation.protocol import evaluate_dropout
from robustemg.experiment import run as experiment
from robustemg.experiment.config import load_run_config
from robustemg.faults.protocol import evaluate_faults
from robustemg.models import (
    CNN3D,
    DECODERS,
    CapsNet3D,
    Decoder,
    LDADecoder,
    build_model,
    load_model,
    save_model,
)
from robustemg.models.decoder import ClosedFormDecoder
from robustemg.preprocessing.prepare import PreparedSubject
from robustemg.realtime import StreamingDecoder

torch.set_num_threads(1)


def test_registry_names_every_model_of_the_grid_and_each_is_a_decoder():
    assert tuple(DECODERS) == MODEL_NAMES
    for name, cls in DECODERS.items():
        assert cls.name == name
        assert isinstance(cls.closed_form, bool) and isinstance(cls.rectified_input, bool)
    lda = LDADecoder(n_grids=2, n_times=10, n_outputs=3)
    assert isinstance(lda, ClosedFormDecoder) and lda.closed_form and not lda.rectified_input
    cnn = CNN3D(n_times=205, n_outputs=4, width=0.125, time_scale=0.5, seed=0)
    assert isinstance(cnn, Decoder) and not cnn.closed_form and cnn.rectified_input


# ------------------------------------------------------------------ the LDA through the protocol

#: Per-mask correct-window counts of the LDA on the smoke subject (10 test masks, all 9
#: offsets, 1512 windows x offsets per mask), computed with the LDA protocol
#: (``lda_protocol.evaluate_dropout_lda``, its own loop) at commit b3e0f82. A change of
#: the smoke subject's synthesis changes them: recompute them at the commit before it.
PINNED_B3E0F82 = {
    "0": [1317] * 10 + [943, 886, 738, 984, 1282, 856, 769, 1306, 927, 878, 427, 950, 504, 893, 1112, 378,
                        907, 575, 1108, 689, 440, 406, 687, 621, 503, 381, 380, 751, 432, 598, 463, 311,
                        404, 378, 378, 384, 378, 378, 378, 378],
    "combined": [1337] * 10 + [1122, 1090, 1220, 911, 1241, 883, 1003, 1278, 1204, 1266, 1277, 1093, 1004,
                               1232, 1083, 864, 805, 697, 760, 828, 821, 614, 693, 378, 967, 952, 908, 1089,
                               628, 715, 378, 398, 705, 521, 761, 559, 728, 857, 516, 382],
}


def _smoke_lda(tmp_path, augmentation, offsets="all"):
    cfg = load_run_config(
        repo_root() / "params" / "smoke.yaml", model="lda", augmentation=augmentation, subject=1,
        overrides={"data.folder": str(tmp_path / "data"), "augment.n_test_masks": 10,
                   "evaluate.offsets": offsets},
    )
    run = experiment.load_run_data(cfg)
    banks = experiment.make_banks(cfg, run.n_grids)
    model = experiment.make_model(cfg, run)
    history = experiment.train_model(cfg, run, model, banks, progress=False)
    return cfg, run, banks, model, history


@pytest.mark.slow  # generates the smoke subject and fits the LDA twice
@pytest.mark.parametrize("augmentation", ["0", "combined"])
def test_lda_through_the_decoder_methods_gives_the_accuracies_of_b3e0f82(tmp_path, augmentation):
    cfg, run, banks, model, history = _smoke_lda(tmp_path, augmentation)
    assert history is model.history_ and model.coef_.abs().sum() > 0  # fitted, scikit-learn style
    result = experiment.evaluate_model(cfg, run, model, banks, progress=False)
    counts = (result.per_mask["accuracy"] * result.per_mask["n_windows"]).round().astype(int)
    assert set(result.per_mask["n_windows"]) == {1512}
    assert counts.tolist() == PINNED_B3E0F82[augmentation]
    # ...and those of the slow reference (each window through forward), at the centre patch.
    center = evaluate_dropout(model, run.prepared.test, banks, window_samples=run.window_samples,
                              step_samples=run.step_samples, offsets="center", rates=[0.0, 0.25])
    reference = evaluate_dropout_reference(model, run.prepared.test, banks, window_samples=run.window_samples,
                                           step_samples=run.step_samples, offsets="center", rates=[0.0, 0.25])
    assert center.per_mask.equals(reference.per_mask)
    for rate, cm in reference.confusion.items():
        np.testing.assert_array_equal(center.confusion[rate], cm)


def test_lda_fit_follows_scikit_learn_conventions():
    rng = np.random.default_rng(0)
    gesture = np.repeat(np.arange(3), 2)
    X = (rng.standard_normal((6, 2, 30, 8, 8)) * (1 + gesture[:, None, None, None, None])).astype(np.float32)
    model = LDADecoder(n_grids=2, n_times=10, n_outputs=4)
    assert model.fit(X, gesture, step_samples=5) is model
    np.testing.assert_array_equal(model.classes_, [0, 1, 2])  # class 3 never seen: -inf intercept
    assert list(model.history_.columns[:3]) == ["epoch", "train_loss", "train_acc"]
    with pytest.raises(ValueError, match=r"X has shape \(6, 2, 30, 8\)"):
        model.fit(X[..., 0], gesture, step_samples=5)
    with pytest.raises(ValueError, match="window_samples=12; expected the model's n_times=10"):
        model.fit(X, gesture, window_samples=12, step_samples=5)


# ------------------------------------------------------------------ saved models


def _three_models():
    lda = LDADecoder(n_grids=2, n_times=20, n_outputs=4, shrinkage=0.3)
    rng = np.random.default_rng(1)
    lda.set_fitted(rng.standard_normal((4, lda.n_features)), np.r_[rng.standard_normal(3), -np.inf],
                   rng.random(lda.n_features) + 0.5)
    return [
        CNN3D(n_times=205, n_outputs=4, width=0.125, time_scale=0.5, activation="ELU", seed=3),
        CapsNet3D(n_times=205, n_outputs=4, width=0.0625, time_scale=0.5, seed=4),
        lda,
    ]


def _same_model(a, b):
    assert type(a) is type(b) and a.hparams == b.hparams and not b.training
    state_a, state_b = a.state_dict(), b.state_dict()
    assert state_a.keys() == state_b.keys()
    for key, value in state_a.items():
        assert torch.equal(value, state_b[key]), key
    x = torch.randn(2, 2, 260, 6, 6)
    a.eval()
    with torch.no_grad():
        torch.testing.assert_close(b.forward_windows(x, a.n_times, 10), a.forward_windows(x, a.n_times, 10),
                                   rtol=0, atol=0)


def test_load_model_round_trip_from_a_file(tmp_path):
    for model in _three_models():
        path = save_model(model, tmp_path / f"{model.name}.pt")
        back = load_model(path)
        _same_model(model, back)
        assert torch.load(path, weights_only=True)["name"] == model.name  # no pickled code
    # The LDA's older numpy file still loads.
    lda = _three_models()[2]
    _same_model(lda, load_model(lda.save_npz(tmp_path / "lda.npz")))


def test_load_model_round_trip_from_a_runs_uri(tmp_path, sqlite_store):
    from robustemg.experiment.tracking import RunLogger, make_client

    uri = sqlite_store(tmp_path / "mlflow.db")
    client = make_client(uri)
    experiment_id = client.create_experiment("saved-models")
    for model in _three_models():
        run_id = client.create_run(experiment_id).info.run_id
        RunLogger(client, run_id, owns_run=False, tracking_uri=uri).log_model(model)
        _same_model(model, load_model(f"runs:/{run_id}", tracking_uri=uri))
        _same_model(model, load_model(f"runs:/{run_id}/model/model.pt", tracking_uri=uri))
    with pytest.raises(ValueError, match="no such run"):
        load_model("runs:/" + "0" * 32, tracking_uri=uri)
    empty = client.create_run(experiment_id).info.run_id
    with pytest.raises(ValueError, match="no artifact 'model/model.pt'"):
        load_model(f"runs:/{empty}", tracking_uri=uri)


def test_load_model_refuses_what_is_not_a_saved_model(tmp_path):
    cnn = _three_models()[0]
    torch.save(cnn.state_dict(), tmp_path / "bare.pt")
    with pytest.raises(ValueError, match="bare.pt: a bare state_dict"):
        load_model(tmp_path / "bare.pt")
    (tmp_path / "text.pt").write_text("not a pickle")
    with pytest.raises(ValueError, match="text.pt: not a file saved with torch.save"):
        load_model(tmp_path / "text.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt: no such model file"):
        load_model(tmp_path / "missing.pt")
    payload = torch.load(save_model(cnn, tmp_path / "m.pt"), weights_only=True)
    torch.save({**payload, "name": "resnet"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="model name 'resnet' is unknown"):
        load_model(tmp_path / "other.pt")
    payload["hparams"]["width"] = 0.25
    torch.save(payload, tmp_path / "wide.pt")
    with pytest.raises(ValueError, match="the weights do not fit cnn3d"):
        load_model(tmp_path / "wide.pt")
    assert isinstance(build_model("lda", n_grids=2, n_times=10, n_outputs=3), LDADecoder)


# ------------------------------------------------------------------ exception safety


class Exploding(torch.nn.Module):
    """A decoder whose forward pass fails (a bad batch, a CUDA error...)."""

    n_outputs = 2

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(()))

    def forward_windows(self, x, window_samples, step_samples):
        raise RuntimeError("boom")


def _segments(n_samples=40, context=0):
    gesture = np.array([0, 1, 0, 1])
    emg = np.random.default_rng(0).standard_normal((4, 2, n_samples + 2 * context, 8, 8)).astype(np.float32)
    return Segments(emg=emg, gesture=gesture, repetition=np.array([1, 1, 2, 2]), fs=1000.0, subject="t",
                    context_samples=context)


def test_protocols_restore_the_mode_and_close_their_bars_when_the_model_raises(monkeypatch):
    import tqdm.auto

    made = []  # strong references: a dropped bar would be closed by its __del__

    class Recorded(tqdm.auto.tqdm):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(tqdm.auto, "tqdm", Recorded)

    def _open_bars():
        return [bar for bar in made if not bar.disable]  # tqdm.close sets disable
    banks = make_mask_banks([0.0, 0.25], n_train=1, n_test=2, seed=0)
    test = _segments()
    prepared = PreparedSubject(train=test, test=test, mean=np.zeros((2, 8, 8), np.float32),
                               std=np.ones((2, 8, 8), np.float32), low_hz=10.0, high_hz=200.0)
    raw = _segments(context=20)
    for protocol in (
        lambda m: evaluate_dropout(m, test, banks, window_samples=10, step_samples=5, rates=[0.0, 0.25],
                                   progress=True),
        lambda m: evaluate_faults(m, raw, prepared, banks, window_samples=10, step_samples=5, faults=["zero"],
                                  rates=[0.25], handlings=["none"], progress=True),
    ):
        model = Exploding().train()
        with pytest.raises(RuntimeError, match="boom"):
            protocol(model)
        assert model.training, "the protocol left the model in eval mode"
        assert made and not _open_bars(), "the protocol left its progress bar open"
        model.eval()
        with pytest.raises(RuntimeError, match="boom"):
            protocol(model)
        assert not model.training


# ------------------------------------------------------------------ streaming the LDA


def test_streaming_decoder_scores_the_lda_on_the_newest_signed_window():
    rng = np.random.default_rng(2)
    model = LDADecoder(n_grids=2, n_times=20, n_outputs=3)
    model.set_fitted(rng.standard_normal((3, model.n_features)), rng.standard_normal(3),
                     np.ones(model.n_features))
    decoder = StreamingDecoder(model, fs=2048.0, mean=np.zeros((2, 8, 8)), std=np.ones((2, 8, 8)),
                               window_samples=20, step_samples=5)
    scores = [decoder.push(rng.standard_normal((2, 5, 8, 8))) for _ in range(9)]
    assert [s is None for s in scores] == [True] * 3 + [False] * 6
    window = decoder.window()  # (G, 20, 6, 6): the preprocessed samples of the last scores
    assert window.min() < 0, "the LDA streams the signed z-score (zero crossings need the sign)"
    expected = model(torch.from_numpy(window)[None]).numpy()[0]
    np.testing.assert_allclose(scores[-1], expected, rtol=1e-5, atol=1e-6)
    decoder.reset()
    assert decoder.push(rng.standard_normal((2, 5, 8, 8))) is None


# ------------------------------------------------------------------ the CLI on every model


@pytest.mark.slow  # a tracked smoke run, then the stream replay and the fault protocol
def test_stream_and_faults_take_a_tracked_lda_run(tmp_path, capsys, sqlite_store, smoke_grid_file):
    from robustemg.cli import main
    from robustemg.experiment.tracking import make_client

    grid_file = smoke_grid_file(tmp_path)
    uri = sqlite_store(tmp_path / "mlflow.db")
    assert main(["run", "--model", "lda", "--augmentation", "combined", "--subject", "1", "--params",
                 str(grid_file), "--track", "--tracking-uri", uri]) == 0
    client = make_client(uri)
    (finished,) = client.search_runs([e.experiment_id for e in client.search_experiments()],
                                     "attributes.status = 'FINISHED'")
    run_id = finished.info.run_id
    assert {a.path for a in client.list_artifacts(run_id, "model")} == {"model/model.pt"}
    capsys.readouterr()

    assert main(["stream", "--run", run_id, "--tracking-uri", uri, "--speed", "0", "--segments", "2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"lda from run {run_id}") and out.count("  segment ") == 2
    assert "latency per step (ms): p50" in out

    assert main(["faults", "--run-id", run_id, "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"lda augmentation combined subject 1 (run {run_id})")
    assert any(name.startswith("fault_zero_") for name in client.get_run(run_id).data.metrics)
