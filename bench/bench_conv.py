"""The exact formulations of the models' Conv3d layers, timed on this CPU (fastconv's dispatch).

For each of CNN3D's layers (paper size: temporal kernels 100, 100, 100, 100, 4) and
CapsNet3D's dilated 3-tap layers, at window length (batch 1, what the per-window
reference and real-time decoding see) and segment length (2458 samples, what
``forward_windows`` sees), prints the best-of-``--repeats`` time of:

- ``conv3d``: ``F.conv3d`` as is (oneDNN or ``slow_conv3d``, torch decides);
- ``cl3d``: ``F.conv3d`` on ``channels_last_3d`` input;
- ``conv2d``: the 2x2 spatial taps folded into channels, a ``Conv2d`` with kernel
  ``(k, 1)`` over (time, position);
- ``unfold``: im2col + one matmul (channels-last, chunked: ``fastconv.conv3d_im2col``);
- ``taps``: one GEMM per temporal tap on a time-major copy with the spatial taps folded
  into channels (``fastconv.conv3d_taps``);
- ``fft``: overlap-save FFT (``fastconv.conv3d_fft``, kernel spectrum precomputed as
  in inference);

and the largest deviation of each from a float64 ``F.conv3d``, relative to the output
scale. ``fastconv.conv3d`` uses the FFT for kernels of at least 16 taps, im2col for
CNN3D's last layer, ``channels_last_3d`` for CapsNet3D's layers of dilation 4 and 16
and one GEMM per tap for dilation 64 (inference); the marked column (``*``) is
what it picks.

    .venv/bin/python bench/bench_conv.py
    .venv/bin/python bench/bench_conv.py --repeats 5 --threads 2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line, repeat_times  # noqa: E402
from robustemg.models import fastconv  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test oracles
from reference import conv3d_folded  # noqa: E402

# (model, layer number, C_in, C_out, kernel time, dilation, grid side at the layer's input)
LAYERS = [
    ("cnn3d", 1, 2, 8, 100, 1, 6),
    ("cnn3d", 2, 8, 16, 100, 1, 5),
    ("cnn3d", 3, 16, 32, 100, 1, 4),
    ("cnn3d", 4, 32, 64, 100, 1, 3),
    ("cnn3d", 5, 64, 128, 4, 1, 2),
    ("capsnet3d", 2, 128, 128, 3, 4, 5),
    ("capsnet3d", 3, 128, 256, 3, 16, 4),
    ("capsnet3d", 4, 256, 256, 3, 64, 3),
]

# Input lengths of each layer in a window / a segment: the previous layers' valid outputs.
WINDOW_T = {"cnn3d": [410, 311, 212, 113, 14], "capsnet3d": [408, 400, 368]}
SEGMENT_T = {"cnn3d": [2458, 2359, 2260, 2161, 2062], "capsnet3d": [2456, 2448, 2416]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(machine_line(args.threads))
    gen = torch.Generator().manual_seed(args.seed)
    counters = {"cnn3d": 0, "capsnet3d": 0}
    print(
        f"{'layer':34s} {'length':>7s}  "
        + "  ".join(f"{n:>13s}" for n in FORMS)
        + "   (ms, rel. error)"
    )
    for model, number, c_in, c_out, k, dilation, side in LAYERS:
        index = counters[model]
        counters[model] += 1
        conv = nn.Conv3d(c_in, c_out, (k, 2, 2), dilation=(dilation, 1, 1))
        with torch.no_grad():
            conv.weight.normal_(0.0, 1.0 / (c_in * 4 * k) ** 0.5, generator=gen)
        w, b = conv.weight.detach(), conv.bias.detach()
        chosen = (
            "fft"
            if fastconv.uses_fft(conv)
            else "unfold"
            if fastconv.uses_im2col(conv)
            else "conv3d"
        )
        for label, length in (
            ("window", WINDOW_T[model][index]),
            ("segment", SEGMENT_T[model][index]),
        ):
            x = torch.rand(1, c_in, length, side, side, generator=gen)
            exact = F.conv3d(x.double(), w.double(), b.double(), dilation=(dilation, 1, 1))
            scale = float(exact.abs().max())
            cells = []
            with torch.inference_mode():
                for name, make in FORMS.items():
                    function = make(x, w, b, dilation, conv)
                    if function is None:
                        cells.append(f"{'-':>13s}")
                        continue
                    err = float((function().double() - exact).abs().max()) / scale
                    best = min(repeat_times(function, args.repeats))
                    mark = "*" if name == chosen else " "
                    cells.append(f"{best * 1e3:7.1f}{mark}{err:5.0e}")
            name = f"{model} conv{number} {c_in}->{c_out} k{k} d{dilation}"
            print(f"{name:34s} {label:>7s}  " + "  ".join(cells))


def _fft(x, w, b, dilation, conv):
    if not fastconv.uses_fft(conv):
        return None
    n_fft = fastconv.fft_block_samples(x.shape[2], w.shape[2])
    spectrum = fastconv.kernel_spectrum(w, n_fft)
    return lambda: fastconv.conv3d_fft(x, w, b, n_fft=n_fft, spectrum=spectrum)


def _unfold(x, w, b, dilation, conv):
    if dilation != 1:
        return None
    return lambda: fastconv.conv3d_im2col(x, w, b)


FORMS = {
    "conv3d": lambda x, w, b, d, conv: lambda: F.conv3d(x, w, b, dilation=(d, 1, 1)),
    "cl3d": lambda x, w, b, d, conv: (
        lambda: F.conv3d(
            x.contiguous(memory_format=torch.channels_last_3d), w, b, dilation=(d, 1, 1)
        )
    ),
    "conv2d": lambda x, w, b, d, conv: lambda: conv3d_folded(x, w, b, d),
    "unfold": _unfold,
    "taps": lambda x, w, b, d, conv: lambda: fastconv.conv3d_taps(x, w, b, d),
    "fft": _fft,
}


if __name__ == "__main__":
    main()
