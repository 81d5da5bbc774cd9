"""StreamingDecoder's opt-in reduced-precision head (head_dtype): bytes, scores, decisions, validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robustemg.models import CapsNet3D
from robustemg.models.capsules import FCCaps, squash
from robustemg.realtime import StreamingDecoder
from robustemg.realtime.head import HEAD_DTYPES, ReducedFCCaps, ReducedLinear
from test_realtime import decoder, raw_stream, small_model

STEP = 10
REDUCED = [d for d in HEAD_DTYPES if d != "float32"]

# Relative tolerance on the scores, against the largest float32 score of the stream.
# Each stored weight is off by at most half a unit in its last place: 2^-9 relative
# for bfloat16 (8 significant bits), 2^-12 for float16 (11 bits) and half a
# quantisation step, max|row| / 254, for int8. The scores are smooth functions of
# sums of many such products whose rounding errors mostly cancel, so they move by
# about that relative amount; the bounds leave a factor of 3 to 5 over the largest
# error measured on the two small models below (bfloat16 1.9e-3, float16 3.2e-4,
# int8 3.9e-3).
RTOL = {"bfloat16": 1e-2, "float16": 1e-3, "int8": 2e-2}


def stream_scores(dec: StreamingDecoder, signal: np.ndarray) -> np.ndarray:
    out = []
    for start in range(0, signal.shape[1] - STEP + 1, STEP):
        scores = dec.push(signal[:, start : start + STEP])
        if scores is not None:
            out.append(scores)
    return np.asarray(out)  # (n_steps, n_outputs)


@pytest.fixture(scope="module")
def streams():
    """Scores of the float32 decoder and of each reduced head, per model, on one stream."""
    signal = raw_stream(205 + 240 * STEP, seed=3)
    result = {}
    for name in ("cnn3d", "capsnet3d"):
        model = small_model(name)
        result[name] = {d: stream_scores(decoder(model, STEP, head_dtype=d), signal) for d in HEAD_DTYPES}
    return result


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
def test_default_head_is_the_float32_decoder_bit_for_bit(name):
    model = small_model(name)
    signal = raw_stream(205 + 30 * STEP, seed=4)
    plain = stream_scores(decoder(model, STEP), signal)
    for setting in (None, "float32"):
        dec = decoder(model, STEP, head_dtype=setting)
        assert dec.head_dtype == "float32"
        np.testing.assert_array_equal(stream_scores(dec, signal), plain)


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
@pytest.mark.parametrize("dtype", REDUCED)
def test_reduced_scores_close_and_decisions_agree(streams, name, dtype):
    ref, got = streams[name]["float32"], streams[name][dtype]
    assert got.shape == ref.shape and len(ref) >= 240
    assert np.isfinite(got).all()
    scale = np.abs(ref).max()
    assert np.abs(got - ref).max() <= RTOL[dtype] * scale
    assert not np.array_equal(got, ref)  # the head really is another computation
    agree = np.mean(got.argmax(axis=1) == ref.argmax(axis=1))
    assert agree >= 0.995


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
@pytest.mark.parametrize("dtype", REDUCED)
def test_reduced_head_weight_bytes(name, dtype):
    model = small_model(name)
    full = decoder(model, STEP)
    reduced = decoder(model, STEP, head_dtype=dtype)
    limit = 0.5 if dtype != "int8" else 0.3
    assert reduced.head_weight_bytes <= limit * full.head_weight_bytes
    assert reduced.head_dtype == dtype
    # Only the head changed: the trunk's stages are compiled from the same weights.
    for a, b in zip(full._stages, reduced._stages, strict=True):
        assert torch.equal(a.bias, b.bias)


@pytest.mark.parametrize("bad", ["fp16", "float64", "", torch.float16, 16, True])
def test_bad_head_dtype_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="head_dtype.*float32.*bfloat16.*float16.*int8"):
        decoder(small_model("cnn3d"), STEP, head_dtype=bad)


def test_reduced_head_needs_a_trunk():
    from robustemg.models import LDADecoder

    lda = LDADecoder(n_grids=2, n_times=205, n_outputs=3)  # unfitted: scores 0, enough here
    with pytest.raises(ValueError, match="head_dtype='int8'.*no convolutional trunk"):
        decoder(lda, STEP, head_dtype="int8")


@pytest.mark.parametrize("dtype", REDUCED)
def test_reduced_fccaps_equals_fccaps_on_its_rounded_weights(dtype):
    """The reduced routing is FCCaps' in float32: exact up to float32 rounding on the same weights."""
    torch.manual_seed(0)
    caps = FCCaps(37, 8, 5, 8)
    with torch.no_grad():
        caps.b.normal_(0.0, 0.1)  # a non-zero prior, so that its layout is checked
    reduced = ReducedFCCaps(caps, dtype, chunk=16)  # 37 capsules: blocks of 16, 16, 5
    # FCCaps with exactly the weights the reduced copy holds, up-cast
    rounded = FCCaps(37, 8, 5, 8)
    with torch.no_grad():
        weight = reduced.weight.float()  # (i, d, k * z)
        if reduced.scale is not None:
            weight = weight * reduced.scale[:, :, None]
        rounded.W.copy_(weight.view(37, 8, 5, 8).permute(2, 0, 1, 3))
        rounded.b.copy_(reduced.prior.float().t().unsqueeze(-1))
    u = squash(torch.randn(3, 37, 8))
    with torch.inference_mode():
        np.testing.assert_allclose(reduced(u), rounded(u), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="expected \\(batch, n_in=37, d_in=8\\)"):
        reduced(torch.zeros(1, 36, 8))


def test_reduced_linear_matches_linear():
    torch.manual_seed(0)
    linear = torch.nn.Linear(40, 7)
    x = torch.randn(4, 40)
    for dtype, rtol in (("bfloat16", 1e-2), ("float16", 1e-3), ("int8", 2e-2)):
        got = ReducedLinear(linear, dtype)(x)
        want = linear(x).detach()
        assert torch.abs(got - want).max() <= rtol * torch.abs(want).max()


def test_capsnet3d_paper_head_bytes():
    """At paper size the capsule head's 32 MB become 16 MB (bfloat16) and 8.5 MB (int8)."""
    from robustemg.realtime.head import ReducedFCCaps as R

    caps = CapsNet3D(seed=0).final_layer
    full = caps.W.numel() * 4 + caps.b.numel() * 4
    for dtype, limit in (("bfloat16", 0.5), ("int8", 0.27)):
        r = R(caps, dtype)
        size = sum(t.numel() * t.element_size() for t in r.buffers())
        assert size <= limit * full
