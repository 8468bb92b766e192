"""Shared timing helpers of the benchmarks: medians, run-by-run alternation, RSS, matmul peak.

Every timed callable must block until its result is ready (``jax.block_until_ready`` for
JAX; PyTorch CPU ops are synchronous). Times are wall-clock seconds (``perf_counter``).
"""

import contextlib
import dataclasses
import os
import pathlib
import resource
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence

import _cpu_load

REPO = pathlib.Path(__file__).resolve().parent.parent
MATMUL_N = 4096  # float32 N x N x N matmul used as this CPU's reachable peak FLOP/s
# float32s streamed through memory for this machine's reachable bandwidth (256 MiB, far
# beyond any cache; 45-180 MB arrays gave the same rate on the 2-core AMD EPYC Zen 4).
STREAM_N = 2 ** 26
# ``settle``: a window in which this process used at most QUIET_SHARE of one CPU is quiet;
# wait at most SETTLE_MAX_S (PyTorch's OpenMP workers spin about 8 ms after a call). The
# window outlasts a scheduler tick (4 ms at HZ=250): Linux may charge other threads' CPU
# time tick by tick, so a shorter window can look quiet while a worker spins.
SETTLE_WINDOW_S = 0.005
SETTLE_QUIET_SHARE = 0.2
SETTLE_MAX_S = 0.1


def median(values: Sequence[float]) -> float:
    """Median of a non-empty sequence (NaN for an empty one)."""
    return statistics.median(values) if values else float("nan")


def quartiles(values: Sequence[float]) -> tuple[float, float]:
    """(25th, 75th) percentiles, linear interpolation (numpy's default); NaNs if empty.

    The spread of the per-pair speed-ups: on a shared 2-core machine the median alone
    hides whether a ratio near a target is a property of the code or of the host.
    """
    if not values:
        return float("nan"), float("nan")
    if len(values) == 1:
        return float(values[0]), float(values[0])
    q1, _, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return q1, q3


def format_range(values: Sequence[float]) -> str | None:
    """``"q1-q3"`` of ``values`` with two decimals (None for none), for the tables."""
    if not values:
        return None
    q1, q3 = quartiles(values)
    return f"{q1:.2f}-{q3:.2f}"


def time_once(fn: Callable[[], object]) -> float:
    """Seconds of one call of ``fn`` (which must block until its work is done)."""
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def settle(*, window_s: float = SETTLE_WINDOW_S, quiet_share: float = SETTLE_QUIET_SHARE,
           max_s: float = SETTLE_MAX_S, cpu_time: Callable[[], float] = time.process_time,
           clock: Callable[[], float] = time.perf_counter,
           sleep: Callable[[float], None] = time.sleep) -> float:
    """Waits until this process's threads stop using the CPU; returns the seconds waited.

    Why: after a call returns, PyTorch's OpenMP workers spin-wait for their next task
    (about 8 ms of CPU after a cpu-small forward, on the 2-core AMD host of session 15),
    and in a run-by-run alternation the call timed next, JAX's, shared the cores with
    them: JAX's cpu-small forward ran 1.3-1.9x slower after a PyTorch call than alone
    (benchmarks/RESULTS.md, session 15). JAX's workers sleep at once. A framework run
    alone never pays for the other's idle threads, so each timed call starts on a quiet
    process.

    Sleeps in ``window_s`` steps until one in which the process (all its threads:
    ``time.process_time``) used at most ``quiet_share`` of a CPU, or ``max_s`` passed.
    """
    start = clock()
    while clock() - start < max_s:
        cpu_before, window_start = cpu_time(), clock()
        sleep(window_s)
        if cpu_time() - cpu_before <= quiet_share * (clock() - window_start):
            break
    return clock() - start


def time_runs(fn: Callable[[], object], *, runs: int, warmup: int) -> list[float]:
    """``warmup`` untimed calls, then the times of ``runs`` calls."""
    for _ in range(warmup):
        fn()
    return [time_once(fn) for _ in range(runs)]


@dataclasses.dataclass
class Alternation:
    """What ``alternate`` measured.

    Attributes:
      times: {name: [runs] seconds}; entry i of every list comes from kept round i.
      settle_s: {name: [runs] seconds ``settle`` waited before each timed call} (empty
        lists when alternating without it).
      rounds: rounds run (kept + discarded).
      foreign_share: for each kept round, the share of the CPUs' time that other
        processes took during its block of rounds; NaN where /proc could not be read.
      clean: False when ``max_rounds`` ran out and disturbed rounds (the least disturbed
        first) had to fill the ``runs``.
    """

    times: dict[str, list[float]]
    settle_s: dict[str, list[float]]
    rounds: int
    foreign_share: list[float]
    clean: bool

    @property
    def discarded(self) -> int:
        """Rounds dropped because other processes used the CPU during them."""
        return self.rounds - len(self.foreign_share)

    def summary(self) -> dict:
        """The JSON fields of a run (everything but ``times``)."""
        return {"rounds": self.rounds, "discarded_rounds": self.discarded,
                "foreign_cpu_share": self.foreign_share, "clean": self.clean,
                "median_settle_ms": {name: 1e3 * median(waits)
                                     for name, waits in self.settle_s.items() if waits}}


def alternate(fns: Mapping[str, Callable[[], object]], *, runs: int, warmup: int,
              max_rounds: int | None = None,
              max_foreign_share: float = _cpu_load.MAX_FOREIGN_SHARE,
              min_block_s: float = _cpu_load.MIN_BLOCK_S,
              counters: Callable[[], _cpu_load.CpuCounters | None] = _cpu_load.read_counters,
              cpus: int | None = None,
              settle_fn: Callable[[], float] | None = settle) -> Alternation:
    """Times several callables run by run (a, b, a, b, ...) so load drifts hit all alike,
    and drops the rounds during which other processes used the CPU.

    Rounds (every callable once) are judged in blocks of consecutive rounds lasting at
    least ``min_block_s``, since the CPU counters count 10 ms ticks and a small preset's
    round lasts a few ms: a block whose foreign CPU time is more than rounding and more
    than ``max_foreign_share`` of the CPUs' time (``_cpu_load.disturbed``) is discarded
    whole, and more rounds are run. Dropping whole rounds keeps every kept entry a pair.

    Args:
      fns: {name: blocking callable}.
      runs: rounds to keep; round i runs every callable once, in the given order.
      warmup: untimed rounds first.
      max_rounds: most rounds to run in all (default ``3 * runs``).
      max_foreign_share: see ``_cpu_load.disturbed``.
      min_block_s: shortest block of rounds judged together.
      counters: reads the CPU counters (tests pass a fake); None from it turns
        discarding off.
      cpus: CPUs the counters cover (default ``os.cpu_count()``).
      settle_fn: called untimed before every timed call, to let the previous call's
        threads go idle (``settle``); None times the calls back to back.

    Returns:
      An ``Alternation``.
    """
    if runs < 1:
        raise ValueError(f"alternate (benchmarks/_timing.py): runs must be >= 1, got {runs}")
    max_rounds = 3 * runs if max_rounds is None else max(max_rounds, runs)
    cpus = cpus or os.cpu_count() or 1
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    kept, dropped, rounds = [], [], 0  # (times, foreign share of the block) per round
    while len(kept) < runs and rounds < max_rounds:
        block, before, start = [], counters(), time.perf_counter()
        while not block or (time.perf_counter() - start < min_block_s
                            and len(kept) + len(block) < runs and rounds < max_rounds):
            round_times = {}
            for name, fn in fns.items():
                waited = settle_fn() if settle_fn is not None else None
                round_times[name] = (time_once(fn), waited)
            block.append(round_times)
            rounds += 1
        wall, after = time.perf_counter() - start, counters()
        if before is None or after is None:
            kept += [(times, float("nan")) for times in block]
            continue
        foreign = _cpu_load.foreign_cpu_s(before, after)
        busy = _cpu_load.disturbed(foreign, wall, cpus, max_share=max_foreign_share)
        (dropped if busy else kept).extend((times, foreign / (cpus * wall)) for times in block)
    clean = len(kept) == runs
    if not clean:
        kept += sorted(dropped, key=lambda r: r[1])[:runs - len(kept)]
    return Alternation(
        times={name: [t[name][0] for t, _ in kept] for name in fns},
        settle_s={name: [t[name][1] for t, _ in kept if t[name][1] is not None]
                  for name in fns},
        rounds=rounds,
        foreign_share=[f for _, f in kept], clean=clean)


DROPPED_LEGEND = (
    f"dropped: rounds discarded and rerun because other processes (or other VMs, as "
    f"steal time) took more than {100 * _cpu_load.MAX_FOREIGN_SHARE:.0f} % of the CPUs' "
    f"time during them (benchmarks/_cpu_load.py); '!': too many, so the least disturbed "
    f"were kept")


def dropped_cell(summary: Mapping | None) -> str | None:
    """The tables' "dropped" cell of an ``Alternation.summary()``: rounds discarded for
    foreign CPU use, with "!" when too many were and disturbed rounds had to be kept."""
    if summary is None:
        return None
    return f"{summary['discarded_rounds']}{'' if summary['clean'] else '!'}"


def pair_ratios(slow: Sequence[float], fast: Sequence[float]) -> list[float]:
    """Per-round ratios ``slow[i] / fast[i]`` (a speed-up of ``fast`` over ``slow``)."""
    if len(slow) != len(fast):
        raise ValueError(f"pair_ratios (benchmarks/_timing.py): need equal run counts, got "
                         f"{len(slow)} and {len(fast)}")
    return [s / f for s, f in zip(slow, fast)]


def rss_mb() -> float:
    """Current resident set size of this process (MiB), from /proc (NaN where absent)."""
    try:
        with open(f"/proc/{os.getpid()}/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes vs KiB


def jax_matmul(n: int = MATMUL_N) -> tuple[Callable[[], object], float]:
    """A blocking jitted n^3 float32 JAX matmul and its FLOPs (2 n^3), to time in the
    rounds of what it is compared with (``alternate``)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    mm = jax.jit(jnp.matmul)
    return (lambda: jax.block_until_ready(mm(a, b))), 2.0 * n**3


def jax_matmul_flops(*, runs: int = 3, n: int = MATMUL_N) -> float:
    """Achieved float32 FLOP/s of a jitted n^3 JAX matmul (median of ``runs``)."""
    fn, flops = jax_matmul(n)
    return flops / median(time_runs(fn, runs=runs, warmup=1))


def utilisation(flops: float, step_s: Sequence[float], rates: Sequence[float]) -> float:
    """Median over rounds of ``flops / step_s[i] / rates[i]``: a step's achieved FLOP/s as
    a fraction of the matmul rate measured in its own round (``rates``, FLOP/s)."""
    if len(step_s) != len(rates) or not step_s:
        raise ValueError(f"utilisation (benchmarks/_timing.py): need one matmul rate per "
                         f"step time, got {len(rates)} rates for {len(step_s)} times")
    return median([flops / s / rate for s, rate in zip(step_s, rates)])


def xla_flops(program) -> float:
    """FLOPs of a compiled (or lowered) JAX program by XLA's cost analysis (NaN where it
    has none)."""
    cost = program.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per program
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


@contextlib.contextmanager
def direct_convolutions():
    """Convolutions traced inside run as XLA's own (``lax.conv_general_dilated``): none
    of ``vtp_jax.ops.conv3d``'s rewrites (Winograd, FFT, unfolds). Trace-time only: a
    program compiled before or after is unaffected."""
    from vtp_jax.ops import conv3d

    saved = conv3d.REWRITE_BACKENDS
    conv3d.REWRITE_BACKENDS = ()
    try:
        yield
    finally:
        conv3d.REWRITE_BACKENDS = saved


def model_flops(fn: Callable, *args) -> float:
    """The model's FLOPs for ``fn(*args)``: XLA's cost analysis of the lowered program
    with direct convolutions (``direct_convolutions``), the count a direct convolution
    executes whatever algorithm runs it. This is how issue 7 counts the reference's
    work (349 GFLOP per ``released`` train step) and what model-FLOP utilisation
    divides by; Winograd and the FFT execute fewer FLOPs than this (``xla_flops`` of the
    compiled program). Lowered, not compiled: the unoptimised program's count is within
    1 % of the compiled one's at the head presets, for a fraction of the time. With
    bfloat16 products (``conv3d.conv_general_dilated_in("bfloat16")``) the wide convs
    stay matrix products over the padded taps: 14 % above the direct count for a
    128 -> 128 conv at 16^3, 7 % at 30^3."""
    import jax

    # A fresh function object: jit's trace cache must not hand back a rewritten trace.
    with direct_convolutions():
        lowered = jax.jit(lambda *a: fn(*a)).lower(*args)
    return xla_flops(lowered)


def jax_stream(n: int = STREAM_N) -> tuple[Callable[[], object], int]:
    """A jitted ``2 * x`` over n float32s (XLA's loop, on every core it uses) and the
    bytes it reads and writes: the memory-side counterpart of ``jax_matmul_flops``.
    Time it in the rounds of what it is compared with (``alternate``, disturbed rounds
    dropped): timed apart, it once read 6.4 GB/s where the alternated rounds gave 23."""
    import jax
    import jax.numpy as jnp

    x = jnp.ones((n // 128, 128), jnp.float32)
    scale = jax.jit(lambda x: x * 2.0)
    return (lambda: jax.block_until_ready(scale(x))), 2 * 4 * x.size


def torch_matmul(n: int = MATMUL_N) -> tuple[Callable[[], object], float]:
    """An n^3 float32 ``torch.mm`` (under the current thread setting) and its FLOPs."""
    import torch

    gen = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=gen)
    b = torch.randn(n, n, generator=gen)
    return (lambda: torch.mm(a, b)), 2.0 * n**3


def torch_matmul_flops(*, runs: int = 3, n: int = MATMUL_N) -> float:
    """Achieved float32 FLOP/s of an n^3 ``torch.mm`` under the current thread setting."""
    fn, flops = torch_matmul(n)
    return flops / median(time_runs(fn, runs=runs, warmup=1))


def add_conv_path_flags(parser) -> None:
    """``--no-winograd`` (the JAX convolutions without Winograd), ``--winograd-f2``
    (Winograd tiles of 2 on every axis, no F(4, 3)), ``--no-fft`` (large kernels
    unfolded) and ``--rewrite-convs`` (which backends get conv3d's rewrites): the
    before/afters of ``vtp_jax/ops/conv3d.py``, ``winograd.py`` and ``fft_conv.py``;
    ``apply_conv_path_flags(args)`` after parsing."""
    parser.add_argument("--no-winograd", action="store_true",
                        help="JAX convolutions without Winograd (vtp_jax/ops/winograd.py)")
    parser.add_argument("--winograd-f2", action="store_true",
                        help="Winograd F(2x2x2, 3x3x3) only (no tiles of 4)")
    parser.add_argument("--no-fft", action="store_true",
                        help="large kernels unfolded, not through the FFT "
                             "(vtp_jax/ops/fft_conv.py)")
    parser.add_argument("--rewrite-convs", choices=("auto", "always", "never"),
                        default="auto",
                        help="conv3d's rewrites on the CPU only (auto, the default), on "
                             "every backend (always: compare them with cuDNN on a GPU), or "
                             "nowhere (never: XLA's own convs)")


def apply_conv_path_flags(args) -> None:
    from vtp_jax.ops import conv3d

    if args.no_winograd:
        conv3d.WINOGRAD_MIN_CHANNELS = 10 ** 9  # no conv has this many channels
    if args.winograd_f2:
        conv3d.WINOGRAD_TILE4_MAX_PAD = 0.0
    if args.no_fft:
        conv3d.FFT_MIN_TAPS = 10 ** 9
    if args.rewrite_convs != "auto":
        conv3d.REWRITE_BACKENDS = ("cpu", "gpu", "tpu") if args.rewrite_convs == "always" \
            else ()


def add_host_memory_flag(parser) -> None:
    """``--default-malloc``: glibc's default mmap policy instead of
    ``vtp_jax.host_memory.keep_freed_host_memory`` (which a run applies to both
    frameworks: they share the process); ``apply_host_memory_flag(args)`` after parsing
    prints and returns whether the kept-heap policy is in force."""
    parser.add_argument("--default-malloc", action="store_true",
                        help="glibc's default malloc policy (big blocks mapped anew on "
                             "every allocation) and JAX's async CPU dispatch, not "
                             "vtp_jax.host_memory's kept heap")


def apply_host_memory_flag(args) -> bool:
    from vtp_jax import host_memory

    kept_heap = False if args.default_malloc else host_memory.keep_freed_host_memory()
    print(f"host memory: {'kept heap (vtp_jax.host_memory)' if kept_heap else 'glibc default'}")
    return kept_heap


def add_matmul_dtype_flag(parser) -> None:
    """``--matmul-dtype``: the JAX heads' Dense products (``VTPHead.matmul_dtype``);
    ``matmul_dtype_of(preset, args)`` after parsing. PyTorch stays float32."""
    parser.add_argument("--matmul-dtype", choices=("config", "float32", "bfloat16"),
                        default="config",
                        help="JAX heads' Dense products (VTPHead.matmul_dtype): as the "
                             "project's CPU configs train the preset (config, the default: "
                             "bfloat16 for cpu-small, configs/common.apply_cpu_scale; "
                             "float32 for the others), or as given; torch stays float32")


def config_matmul_dtype(preset: str) -> str:
    """The Dense products' precision the project's CPU-scale configs train ``preset``
    with (``configs.common.apply_cpu_scale``), float32 for a preset they do not use."""
    if str(REPO) not in sys.path:  # configs/ is a top-level folder, not installed
        sys.path.insert(0, str(REPO))
    from configs import common

    config = common.base_config()
    common.apply_cpu_scale(config)
    if config.model.head_preset != preset:
        return "float32"
    return config.model.head_options.get("matmul_dtype", "float32")


def matmul_dtype_of(preset: str, args) -> str:
    """``--matmul-dtype`` resolved for ``preset``."""
    return config_matmul_dtype(preset) if args.matmul_dtype == "config" else args.matmul_dtype


def conv_paths() -> dict:
    """conv3d's dispatch settings in force (what ``apply_conv_path_flags`` set), for the
    JSON of a run."""
    from vtp_jax.ops import conv3d

    return {"rewrite_backends": list(conv3d.REWRITE_BACKENDS),
            "winograd_min_channels": conv3d.WINOGRAD_MIN_CHANNELS,
            "winograd_tile4_max_pad": conv3d.WINOGRAD_TILE4_MAX_PAD,
            "fft_min_taps": conv3d.FFT_MIN_TAPS}


def add_run_setting_flags(parser, *, alternates: bool = True) -> None:
    """The flags every benchmark shares: conv3d's dispatch (``add_conv_path_flags``), the
    host-memory policy (``add_host_memory_flag``) and ``--rolled-threefry`` (JAX's own
    CPU lowering of the PRNG hash instead of ``vtp_jax.cpu_threefry``'s); with
    ``alternates`` (benchmarks timed through ``alternate``) also ``--no-settle``."""
    add_conv_path_flags(parser)
    add_host_memory_flag(parser)
    parser.add_argument("--rolled-threefry", action="store_true",
                        help="JAX's rolled CPU lowering of threefry2x32, not "
                             "vtp_jax.cpu_threefry's unrolled one (the same bits)")
    if not alternates:
        return
    parser.add_argument("--no-settle", action="store_true",
                        help="alternate the timed calls back to back, without waiting for "
                             "the previous call's threads to go idle (_timing.settle)")


def apply_run_setting_flags(args) -> dict:
    """Applies ``add_run_setting_flags``'s flags; returns what is in force, for the JSON of
    a run: ``{"conv_paths": ..., "kept_heap": ..., "unrolled_threefry": ...}``, and
    ``"settled_alternation"`` where the parser has ``--no-settle``; ``settle_fn(args)``
    gives ``alternate``'s argument."""
    from vtp_jax import cpu_threefry

    apply_conv_path_flags(args)
    kept_heap = apply_host_memory_flag(args)
    unrolled = False if args.rolled_threefry else cpu_threefry.unroll_cpu_threefry()
    print(f"threefry on the CPU: {'unrolled (vtp_jax.cpu_threefry)' if unrolled else 'rolled'}")
    settings = {"conv_paths": conv_paths(), "kept_heap": kept_heap,
                "unrolled_threefry": unrolled}
    if hasattr(args, "no_settle"):
        print(f"alternation: {'back to back' if args.no_settle else 'settled (_timing.settle)'}")
        settings["settled_alternation"] = not args.no_settle
    return settings


def settle_fn(args) -> Callable[[], float] | None:
    """``alternate``'s ``settle_fn`` under ``--no-settle`` (None) or without (``settle``)."""
    return None if args.no_settle else settle


def load_average() -> str:
    """The 1/5/15-minute load averages, as ``uptime`` prints them."""
    try:
        return "%.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        return "n/a"


def print_table(rows: Sequence[Mapping[str, object]], columns: Sequence[str]) -> None:
    """Prints ``rows`` as a markdown table of ``columns`` (floats with 4 significant digits)."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)
    print("| " + " | ".join(columns) + " |")
    print("|" + "|".join("---" for _ in columns) + "|")
    for row in rows:
        print("| " + " | ".join(fmt(row.get(c)) for c in columns) + " |")
