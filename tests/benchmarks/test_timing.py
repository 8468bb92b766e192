"""The benchmarks' timing helpers (benchmarks/_timing.py) against numpy."""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "benchmarks"))
import _timing  # noqa: E402


@pytest.mark.parametrize("n", [2, 5, 9, 21])
def test_quartiles_match_numpy_percentiles(n):
    values = list(np.random.default_rng(n).lognormal(size=n))
    np.testing.assert_allclose(_timing.quartiles(values), np.percentile(values, [25, 75]))
    q1, q3 = np.percentile(values, [25, 75])
    assert _timing.format_range(values) == f"{q1:.2f}-{q3:.2f}"


def test_quartiles_of_one_and_none():
    assert _timing.quartiles([1.5]) == (1.5, 1.5)
    assert all(np.isnan(_timing.quartiles([])))
    assert _timing.format_range([]) is None


def test_pair_ratios_and_median():
    assert _timing.pair_ratios([2.0, 3.0, 8.0], [1.0, 1.5, 2.0]) == [2.0, 2.0, 4.0]
    assert _timing.median([2.0, 2.0, 4.0]) == np.median([2.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="equal run counts, got 2 and 1"):
        _timing.pair_ratios([1.0, 2.0], [1.0])


class _FakeProcess:
    """A clock and CPU counter: sleeping ``s`` advances the clock by ``s`` and the CPU time
    by the next entry of ``cpu_per_window`` (0 once they run out)."""

    def __init__(self, cpu_per_window):
        self.now, self.cpu, self.cpu_per_window = 0.0, 0.0, list(cpu_per_window)

    def sleep(self, s):
        self.now += s
        self.cpu += self.cpu_per_window.pop(0) if self.cpu_per_window else 0.0


def _settle(proc, **kwargs):
    return _timing.settle(cpu_time=lambda: proc.cpu, clock=lambda: proc.now,
                          sleep=proc.sleep, **kwargs)


def test_settle_waits_through_a_spinning_worker_for_one_quiet_window():
    # Another thread charged a 4 ms tick in each of the first three 5 ms windows.
    proc = _FakeProcess([0.004, 0.004, 0.004, 0.0001])
    assert _settle(proc, window_s=0.005, quiet_share=0.2) == pytest.approx(0.020)
    assert proc.cpu_per_window == []


def test_settle_returns_after_one_window_on_a_quiet_process():
    proc = _FakeProcess([0.0002])
    assert _settle(proc, window_s=0.005, quiet_share=0.2) == pytest.approx(0.005)


def test_settle_gives_up_after_max_s():
    proc = _FakeProcess([0.005] * 100)  # a thread that never stops
    assert _settle(proc, window_s=0.005, max_s=0.03) == pytest.approx(0.03)


def test_alternate_settles_before_every_timed_call_and_reports_the_waits():
    log = []

    def settle_fn():
        log.append("settle")
        return 0.002

    fns = {"a": lambda: log.append("a"), "b": lambda: log.append("b")}
    measured = _timing.alternate(fns, runs=2, warmup=1, counters=lambda: None,
                                 settle_fn=settle_fn)
    # The warm-up round is not settled; each timed call is.
    assert log == ["a", "b"] + ["settle", "a", "settle", "b"] * 2
    assert measured.settle_s == {"a": [0.002, 0.002], "b": [0.002, 0.002]}
    assert measured.summary()["median_settle_ms"] == {"a": 2.0, "b": 2.0}
    unsettled = _timing.alternate(fns, runs=2, warmup=0, counters=lambda: None,
                                  settle_fn=None)
    assert unsettled.settle_s == {"a": [], "b": []}
    assert unsettled.summary()["median_settle_ms"] == {}


def test_only_alternating_benchmarks_take_no_settle():
    import argparse

    alternating, single = argparse.ArgumentParser(), argparse.ArgumentParser()
    _timing.add_run_setting_flags(alternating)
    _timing.add_run_setting_flags(single, alternates=False)
    args = alternating.parse_args(["--no-settle"])
    assert _timing.settle_fn(args) is None
    assert _timing.settle_fn(alternating.parse_args([])) is _timing.settle
    with pytest.raises(SystemExit):
        single.parse_args(["--no-settle"])


def test_model_flops_count_the_direct_convolution_that_winograd_undercuts():
    import jax
    import jax.numpy as jnp

    from vtp_jax.ops import conv3d

    # A 3x3x3 'SAME' 16 -> 24 conv on 16^3 voxels: one Winograd conv on the CPU.
    def conv(x, w):
        return conv3d.conv_general_dilated(x, w, (1, 1, 1), "SAME",
                                           dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))

    x, w = jnp.ones((1, 16, 16, 16, 16)), jnp.ones((3, 3, 3, 16, 24))
    # A direct 'SAME' conv multiplies and adds C * O per in-volume tap of each output
    # voxel: 3 n - 2 taps along an axis of n.
    taps = sum(0 <= i + d < 16 for i in range(16) for d in (-1, 0, 1))
    assert taps == 3 * 16 - 2
    expected = 2 * 16 * 24 * taps**3
    assert _timing.model_flops(conv, x, w) == expected
    # Its gradient (input and kernel): two such products; the forward is dead code.
    grad = jax.grad(lambda x, w: conv(x, w).sum(), argnums=(0, 1))
    assert _timing.model_flops(grad, x, w) == 2 * expected
    # The Winograd program that runs executes far fewer, and is still the one jit runs
    # after the direct-convolution count: the switch is trace-time and restored.
    executed = _timing.xla_flops(jax.jit(conv).lower(x, w).compile())
    assert 0 < executed < expected / 3
    assert conv3d.REWRITE_BACKENDS == ("cpu",)


def test_direct_convolutions_restores_the_rewrites_after_an_error():
    from vtp_jax.ops import conv3d

    with pytest.raises(RuntimeError, match="inside"):
        with _timing.direct_convolutions():
            assert not conv3d.rewrites_apply()
            raise RuntimeError("inside")
    assert conv3d.rewrites_apply()


def test_utilisation_sets_each_round_against_its_own_matmul_rate():
    step_s = [1.0, 2.0, 3.0]
    rates = [300.0, 100.0, 200.0]  # FLOP/s of the matmul in the same rounds
    per_round = 1000.0 / np.array(step_s) / np.array(rates)  # 3.33, 5, 1.67
    got = _timing.utilisation(1000.0, step_s, rates)
    assert got == pytest.approx(np.median(per_round))
    # Not the median step over the median rate (1000 / 2 / 200 = 2.5).
    assert got != pytest.approx(1000.0 / np.median(step_s) / np.median(rates))
    with pytest.raises(ValueError, match="one matmul rate per step time"):
        _timing.utilisation(1.0, [1.0, 2.0], [1.0])


@pytest.mark.parametrize("preset, expected", [("cpu-small", "bfloat16"), ("cpu-tiny", "float32"),
                                              ("released", "float32"), ("paper", "float32")])
def test_benchmarks_run_each_head_in_the_precision_the_configs_train_it(preset, expected):
    import argparse

    from configs import campus, demo, panoptic, shelf

    parser = argparse.ArgumentParser()
    _timing.add_matmul_dtype_flag(parser)
    assert _timing.matmul_dtype_of(preset, parser.parse_args([])) == expected
    # The CPU configs the benchmark stands for build their head in that precision.
    for config in (campus.get_config("cpu"), shelf.get_config("cpu"),
                   panoptic.get_config("cpu"), demo.get_config()):
        if config.model.head_preset == preset:
            assert config.model.head_options.get("matmul_dtype", "float32") == expected
    for given in ("float32", "bfloat16"):
        args = parser.parse_args(["--matmul-dtype", given])
        assert _timing.matmul_dtype_of(preset, args) == given
