"""The CPN's convolutions and forward against this machine's memory bandwidth.

Usage:
  .venv/bin/python benchmarks/bench_bandwidth.py [--runs 15] [--cases NAME ...] --json OUT

Per case (batch 1, forward, inference as the frame runs it): the median time of
alternated runs; XLA's FLOPs and the achieved FLOP/s against the float32 4096^2 matmul
rate; and the least memory traffic its compiled program can have (``_hlo_traffic``: each
instruction writes its output once, every output but the program's is read at least
once) over the time, against the streaming bandwidth of a jitted ``2 * x`` on 256 MiB
timed in the same alternated rounds (``_timing.jax_stream``). A case at a large share
of that bandwidth cannot run much faster without moving fewer bytes, whatever its FLOP/s.

Cases: the V2V CPN's single convolutions at 80x80x20 and its lower levels
(``vtp_jax.ops.conv3d.conv_general_dilated`` as the models call it; the k7 front conv
with its kernel spectrum computed once, as ``vtp_jax.models.kernel_cache`` does), the
whole CPN forward (``V2VNet(1)``, spectrum cached), and the cpu-small VTP head forward
(one proposal) for contrast.
"""

import argparse
import json
import pathlib
import platform
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _hlo_traffic  # noqa: E402
import bench_conv  # noqa: E402
import _timing  # noqa: E402

from vtp_jax.models.kernel_cache import with_kernel_cache  # noqa: E402
from vtp_jax.models.v2v import V2VNet  # noqa: E402
from vtp_jax.models.vtp_head import vtp_head_preset  # noqa: E402
from vtp_jax.ops import conv3d, fft_conv  # noqa: E402

NUM_JOINTS = 17
CPN_SHAPE = (1, 80, 80, 20, NUM_JOINTS)
# The V2V CPN's convolutions of bench_conv.py: name -> (spatial [X, Y, Z], C, O, kernel).
CONVS = {name: bench_conv.SHAPES[name] for name in
         ("cpn 17>16 k7", "cpn 16>32", "cpn 32>32", "cpn 64>64 l1", "cpn 128 l2")}
CASES = (*CONVS, "cpn forward", "head cpu-small forward")
STREAM = "2 * x on 256 MiB"


def _conv_case(spatial, c, o, k):
    key_x, key_w = jax.random.split(jax.random.key(0))
    x = jax.random.normal(key_x, (1, *spatial, c))
    w = jax.random.normal(key_w, (k, k, k, c, o)) * 0.1
    if k > 3:  # the FFT path, with the spectrum computed once (inference)
        pads = ((k // 2, k // 2),) * 3
        spectrum = jax.jit(lambda w: fft_conv.kernel_spectrum(x.shape, w, pads))(w)
        return (jax.jit(lambda x, w, s: fft_conv.conv3d_fft(x, w, pads, s)),
                (x, w, spectrum))

    def conv(x, w):
        return conv3d.conv_general_dilated(x, w, (1, 1, 1), "SAME",
                                           dimension_numbers=bench_conv.DN)

    return jax.jit(conv), (x, w)


def _cpn_case():
    v2v = V2VNet(1)
    x = jax.random.uniform(jax.random.key(0), CPN_SHAPE)
    variables = jax.jit(lambda k: v2v.init(k, x, train=False))(jax.random.key(1))
    variables = with_kernel_cache(v2v, variables, x, train=False)
    return jax.jit(lambda v, x: v2v.apply(v, x, train=False)), (variables, x)


def _head_case():
    head = vtp_head_preset("cpu-small", NUM_JOINTS)
    cubes = jax.random.uniform(jax.random.key(0), (1, *head.cube_shape, NUM_JOINTS))
    valid = jnp.ones(1, bool)
    variables = jax.jit(lambda k: head.init(k, cubes, valid, train=False))(jax.random.key(1))
    return (jax.jit(lambda v, c: head.apply(v, c, valid, train=False)), (variables, cubes))


def build(name):
    """(compiled, args) of a case."""
    if name in CONVS:
        fn, args = _conv_case(*CONVS[name])
    elif name == "cpn forward":
        fn, args = _cpn_case()
    else:
        fn, args = _head_case()
    return fn.lower(*args).compile(), args


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--json", type=pathlib.Path)
    _timing.add_run_setting_flags(parser)
    args = parser.parse_args(argv)
    settings = _timing.apply_run_setting_flags(args)

    matmul = _timing.jax_matmul_flops()
    stream_fn, stream_bytes = _timing.jax_stream()
    built, rows = {STREAM: stream_fn}, []
    for name in args.cases:
        compiled, case_args = build(name)
        traffic = _hlo_traffic.entry_traffic(compiled.as_text())
        built[name] = (lambda c=compiled, a=case_args: jax.block_until_ready(c(*a)))
        rows.append({"case": name, "gflop": _timing.xla_flops(compiled) / 1e9,
                     "traffic_mb": traffic.lower_bound / 1e6,
                     "loops": traffic.loops, "in_place": traffic.in_place})
    measured = _timing.alternate(built, runs=args.runs, warmup=args.warmup,
                                 settle_fn=_timing.settle_fn(args))
    stream = stream_bytes / _timing.median(measured.times[STREAM])
    print(f"jax streaming bandwidth ({STREAM}, alternated with the cases): "
          f"{stream / 1e9:.1f} GB/s; float32 4096^2 matmul: {matmul / 1e9:.1f} GFLOP/s")
    for row in rows:
        seconds = _timing.median(measured.times[row["case"]])
        row["ms"] = 1e3 * seconds
        row["gb_per_s"] = row["traffic_mb"] / 1e3 / seconds
        row["stream_pct"] = 100 * row["gb_per_s"] * 1e9 / stream
        row["gflop_per_s"] = row["gflop"] / seconds
        row["matmul_pct"] = 100 * row["gflop_per_s"] * 1e9 / matmul
    _timing.print_table(rows, ["case", "ms", "gflop", "gflop_per_s", "matmul_pct",
                               "traffic_mb", "gb_per_s", "stream_pct", "loops"])
    print("traffic_mb: the least the compiled program reads and writes (benchmarks/"
          "_hlo_traffic.py); gb_per_s: that over the time, a floor on the rate achieved; "
          "loops: a while loop inside, whose body's writes are not counted")
    print(f"dropped: {_timing.dropped_cell(measured.summary())}; "
          f"load average {_timing.load_average()}")
    if args.json:
        result = {"platform": platform.platform(), "jax": jax.__version__,
                  "stream_bytes_per_s": stream, "matmul_flops_per_s": matmul,
                  "rows": rows, "rounds": measured.summary(), **settings}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
