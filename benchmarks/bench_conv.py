"""Single 3D convolutions of the models: forward and forward + backward, JAX paths vs torch.

Usage:
  .venv/bin/python benchmarks/bench_conv.py [--shapes NAME ...] [--torch] --json OUT

Per shape (the V2V CPN's and the VTP heads' convolutions, batch 1, "SAME" padding):
``forward`` is the jitted conv; ``fwd+bwd`` the jitted ``jax.grad`` of ``sum(conv(x, w)^2)``
with respect to both the input and the kernel. Columns: ``vtp_jax.ops.conv3d`` as the
models use it (``conv_general_dilated``: unfold + custom backward / output-side
products), the same forward with autodiff's backward (``conv_general_dilated_autodiff``),
XLA's own 3D convolution (``lax.conv_general_dilated``), Winograd F(2x2x2, 3x3x3) and
F(4x4x4, 3x3x3) on every axis (``vtp_jax.ops.winograd.conv3x3``, k3 only; the
``vtp_jax`` column picks the tile per axis), the FFT convolution
(``vtp_jax.ops.fft_conv.conv3d_fft``, k >= 5) and, with ``--torch``, eager
``torch.nn.Conv3d`` (2 threads). Medians of ``--runs`` after one warm-up call.
"""

import argparse
import json
import pathlib
import platform
import sys

import jax
import jax.numpy as jnp
from jax import lax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _timing  # noqa: E402

from vtp_jax.ops import conv3d, fft_conv, winograd  # noqa: E402


DN = ("NDHWC", "DHWIO", "NDHWC")
# name: (spatial [X, Y, Z], C, O, kernel)
SHAPES = {
    "cpn 17>16 k7": ((80, 80, 20), 17, 16, 7),
    "cpn 16>32": ((80, 80, 20), 16, 32, 3),
    "cpn 32>32": ((80, 80, 20), 32, 32, 3),
    "cpn 64>64 l1": ((40, 40, 10), 64, 64, 3),
    "cpn 128 l2": ((20, 20, 5), 128, 128, 3),
    "head-s 17>32": ((16, 16, 16), 17, 32, 3),
    "head-s 32>64": ((16, 16, 16), 32, 64, 3),
    "head-s 128>17": ((16, 16, 16), 128, 17, 3),
    "head-s 17>17": ((16, 16, 16), 17, 17, 3),
    "rel 128>256": ((30, 30, 30), 128, 256, 3),
    "rel 512>17": ((30, 30, 30), 512, 17, 3),
    "paper 256>256": ((32, 32, 32), 256, 256, 3),
}
JAX_PATHS = {
    "vtp_jax": conv3d.conv_general_dilated,
    "autodiff": conv3d.conv_general_dilated_autodiff,
    "xla3d": lax.conv_general_dilated,
    # Winograd with its own backward, whatever the dispatch thresholds.
    "winograd_f2": lambda x, w, *args, **kwargs: winograd.conv3x3(x, w, 2),
    "winograd_f4": lambda x, w, *args, **kwargs: winograd.conv3x3(x, w, 4),
    "fft": lambda x, w, *args, **kwargs: fft_conv.conv3d_fft(
        x, w, ((w.shape[0] // 2, w.shape[0] // 2),) * 3),
}


def _median_ms(fn, runs):
    return 1e3 * _timing.median(_timing.time_runs(fn, runs=runs, warmup=1))


def bench_jax(spatial, c, o, k, runs):
    key_x, key_w = jax.random.split(jax.random.key(0))
    x = jax.random.normal(key_x, (1, *spatial, c))
    w = jax.random.normal(key_w, (k, k, k, c, o)) * 0.1
    out = {}
    for name, conv in JAX_PATHS.items():
        if (name.startswith("winograd") and k != 3) or (name == "fft" and k < 5):
            continue

        def f(x, w, conv=conv):
            return conv(x, w, (1, 1, 1), "SAME", dimension_numbers=DN)

        fwd = jax.jit(f)
        grad = jax.jit(jax.grad(lambda x, w: jnp.sum(f(x, w) ** 2), argnums=(0, 1)))
        out[name] = {"forward_ms": _median_ms(lambda: jax.block_until_ready(fwd(x, w)), runs),
                     "fwd_bwd_ms": _median_ms(lambda: jax.block_until_ready(grad(x, w)), runs)}
    return out


def bench_torch(spatial, c, o, k, runs):
    import torch

    torch.set_num_threads(2)
    x = torch.randn(1, c, *spatial, requires_grad=True)
    conv = torch.nn.Conv3d(c, o, k, padding=k // 2, bias=False)

    def forward():
        with torch.no_grad():
            conv(x)

    def fwd_bwd():
        x.grad, conv.weight.grad = None, None
        (conv(x) ** 2).sum().backward()

    return {"forward_ms": _median_ms(forward, runs), "fwd_bwd_ms": _median_ms(fwd_bwd, runs)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="+", choices=sorted(SHAPES), default=list(SHAPES))
    parser.add_argument("--torch", action="store_true", help="also time torch.nn.Conv3d")
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--json", type=pathlib.Path)
    _timing.add_run_setting_flags(parser, alternates=False)  # time_runs, one path at a time
    args = parser.parse_args(argv)
    settings = _timing.apply_run_setting_flags(args)
    columns = list(JAX_PATHS) + (["torch"] if args.torch else [])
    print("| conv | " + " | ".join(f"{c} fwd / fwd+bwd ms" for c in columns) + " |")
    print("|---|" + "---|" * len(columns))
    results = {"platform": platform.platform(), "jax": jax.__version__,
               "load_average_before": _timing.load_average(), "shapes": {}}
    for name in args.shapes:
        spatial, c, o, k = SHAPES[name]
        row = bench_jax(spatial, c, o, k, args.runs)
        if args.torch:
            row["torch"] = bench_torch(spatial, c, o, k, args.runs)
        results["shapes"][name] = row
        cells = [f"{row[col]['forward_ms']:.1f} / {row[col]['fwd_bwd_ms']:.1f}" if col in row
                 else "-" for col in columns]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    if args.json:
        results["load_average_after"] = _timing.load_average()
        results.update(settings)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
