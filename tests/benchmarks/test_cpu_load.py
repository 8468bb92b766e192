"""Discarding the benchmark rounds that other processes disturbed (benchmarks/_cpu_load.py and
``_timing.alternate``)."""

import json
import math
import pathlib
import subprocess
import sys
import time
import types

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "benchmarks"))
import _cpu_load  # noqa: E402
import _timing  # noqa: E402

TICK_S = 1.0 / _cpu_load.clock_ticks_per_s()
LINUX_PROC = pathlib.Path("/proc/stat").exists() and pathlib.Path("/proc/self/stat").exists()

PROC_STAT = ("cpu  1000 7 300 5000 40 11 13 17 99 0\n"
             "cpu0 500 3 150 2500 20 5 6 8 50 0\n"
             "intr 12345\n")


def test_busy_ticks_sum_user_nice_system_irq_softirq_steal():
    assert _cpu_load.parse_busy_ticks(PROC_STAT) == 1000 + 7 + 300 + 11 + 13 + 17


@pytest.mark.parametrize("text", ["", "intr 1 2 3\n", "cpu 1 2 3\n"])
def test_malformed_proc_stat_is_named(text):
    with pytest.raises(ValueError, match=r"/proc/stat: expected a first line 'cpu user"):
        _cpu_load.parse_busy_ticks(text)


def test_own_ticks_are_utime_plus_stime_after_a_name_with_spaces_and_parentheses():
    fields = ["S", "1", "2", "3", "0", "-1", "4194560", "10", "0", "0", "0", "17", "5"]
    text = "4242 (py (x) y) " + " ".join(fields + ["0", "0", "20", "0"])
    assert _cpu_load.parse_own_ticks(text) == 17 + 5
    with pytest.raises(ValueError, match=r"/proc/self/stat: expected at least 15 fields"):
        _cpu_load.parse_own_ticks("4242 (py) S 1 2")


@pytest.mark.parametrize("foreign_s, wall_s, expected", [
    (0.0, 1.0, False),
    (TICK_S * _cpu_load.MIN_FOREIGN_TICKS, 0.001, False),  # rounding only, however short
    (0.09, 1.0, False),  # under 5 % of 2 CPUs x 1 s
    (0.11, 1.0, True),
    (0.5, 0.05, True),
])
def test_disturbed_needs_more_than_rounding_and_the_share(foreign_s, wall_s, expected):
    assert _cpu_load.disturbed(foreign_s, wall_s, cpus=2) is expected


def _fake_counters(foreign_ticks_per_block):
    """Counters whose busy count grows by a block's foreign ticks between its two reads."""
    reads = []
    state = {"busy": 0, "own": 0}

    def counters():
        index = len(reads)
        if index % 2 == 1:  # the read after block index // 2
            state["busy"] += foreign_ticks_per_block[index // 2]
        reads.append(index)
        return _cpu_load.CpuCounters(state["busy"], state["own"])

    return counters


@pytest.fixture
def sleep(monkeypatch):
    """A fake clock for ``_timing``: time passes only when a timed callable "sleeps", so
    the rounds' times and the blocks' lengths do not depend on the machine's load."""
    now = [0.0]
    monkeypatch.setattr(_timing, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))

    def advance(seconds):
        now[0] += seconds

    return advance


def test_alternate_reruns_a_disturbed_round_and_keeps_pairs_aligned(sleep):
    log = []

    def slow_in_round(name, slow_round):
        def fn():
            log.append(name)
            sleep(0.03 if (len(log) - 1) // 2 == slow_round else 0.001)
        return fn

    # Round 1 (0-based) is slow for both and disturbed: it must go, as a pair.
    fns = {"a": slow_in_round("a", 1), "b": slow_in_round("b", 1)}
    measured = _timing.alternate(fns, runs=3, warmup=0, min_block_s=0.0,
                                 counters=_fake_counters([0, 500, 0, 0]), cpus=2)
    assert (measured.rounds, measured.discarded, measured.clean) == (4, 1, True)
    assert len(log) == 8 and all(len(v) == 3 for v in measured.times.values())
    assert max(measured.times["a"] + measured.times["b"]) < 0.025
    assert measured.foreign_share == [0.0, 0.0, 0.0]
    assert _timing.dropped_cell(measured.summary()) == "1"


def test_short_rounds_are_judged_and_dropped_in_blocks(sleep):
    fns = {"a": lambda: sleep(0.002), "b": lambda: sleep(0.002)}
    # The first block (at least 40 ms: several rounds) is disturbed, the next ones not.
    measured = _timing.alternate(fns, runs=12, warmup=0, min_block_s=0.04,
                                 counters=_fake_counters([50, 0, 0, 0, 0, 0]), cpus=2)
    assert measured.clean and len(measured.times["a"]) == 12
    assert 4 <= measured.discarded == measured.rounds - 12 <= 12
    assert measured.foreign_share == [0.0] * 12


def test_alternate_keeps_the_least_disturbed_when_rounds_run_out(sleep):
    calls = []

    def fn():  # round r sleeps r + 1 ms, so a kept time tells its round
        calls.append(None)
        sleep(0.001 * len(calls))

    measured = _timing.alternate({"a": fn}, runs=2, warmup=0, max_rounds=4, min_block_s=0.0,
                                 counters=_fake_counters([900, 700, 30, 50]), cpus=2)
    assert (measured.rounds, measured.discarded, measured.clean) == (4, 2, False)
    # Rounds 2 and 3 were the least disturbed (shares ~50 and ~60 against >1000).
    assert measured.foreign_share[0] < measured.foreign_share[1] < 200
    assert 0.0025 < measured.times["a"][0] < measured.times["a"][1]
    summary = measured.summary()
    assert summary["discarded_rounds"] == 2 and summary["clean"] is False
    assert _timing.dropped_cell(summary) == "2!"


def test_alternate_without_counters_discards_nothing():
    measured = _timing.alternate({"a": lambda: None}, runs=3, warmup=0,
                                 counters=lambda: None)
    assert (measured.rounds, measured.discarded, measured.clean) == (3, 0, True)
    assert all(math.isnan(f) for f in measured.foreign_share)
    with pytest.raises(ValueError, match="runs must be >= 1, got 0"):
        _timing.alternate({"a": lambda: None}, runs=0, warmup=0)


@pytest.mark.skipif(not LINUX_PROC, reason="needs Linux /proc")
def test_a_child_burning_cpu_is_foreign_and_our_own_work_is_ours():
    before = _cpu_load.read_counters()
    deadline = time.process_time() + 0.3
    while time.process_time() < deadline:
        pass
    after = _cpu_load.read_counters()
    assert after.own_ticks - before.own_ticks >= round(0.2 / TICK_S)

    burn = [sys.executable, "-c",
            "import time\nt = time.process_time() + 0.4\nwhile time.process_time() < t: pass"]
    before = _cpu_load.read_counters()
    subprocess.run(burn, check=True)
    after = _cpu_load.read_counters()
    assert _cpu_load.foreign_cpu_s(before, after) >= 0.3

    # The real counters: a round spent waiting on a busy child is discarded.
    measured = _timing.alternate({"child": lambda: subprocess.run(burn, check=True)},
                                 runs=1, warmup=0, max_rounds=2)
    assert (measured.rounds, measured.clean) == (2, False)
    assert measured.foreign_share[0] > _cpu_load.MAX_FOREIGN_SHARE


def test_bench_head_reports_its_rounds(tmp_path):
    """The side-by-side benchmark end to end at cpu-tiny (forward only, 2 rounds): the table
    has the dropped column and the JSON the rounds of every phase."""
    pytest.importorskip("torch")
    pytest.importorskip("sinkhorn_transformer")
    out = tmp_path / "head.json"
    script = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "bench_head.py"
    run = subprocess.run(
        [sys.executable, str(script), "--preset", "cpu-tiny", "--framework", "both",
         "--runs", "2", "--warmup", "0", "--matmul-runs", "0", "--forward-only",
         "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "| dropped |" in run.stdout and "dropped: rounds discarded" in run.stdout
    assert "| model GFLOP |" in run.stdout
    report = json.loads(out.read_text())
    assert report["max_foreign_share"] == _cpu_load.MAX_FOREIGN_SHARE
    assert report["unrolled_threefry"] is True  # vtp_jax.cpu_threefry, as train.py runs
    assert report["settled_alternation"] is True  # _timing.settle before each timed call
    (result,) = report["results"]
    rounds = result["forward_rounds"]
    assert set(rounds["median_settle_ms"]) == {"jax", "torch"}
    assert rounds["rounds"] == 2 + rounds["discarded_rounds"]
    assert len(rounds["foreign_cpu_share"]) == len(result["forward_speedup_runs"]) == 2
    assert len(result["jax"]["forward_runs_s"]) == len(result["torch"]["forward_runs_s"]) == 2
    # Both FLOP counts of the forward: the model's (direct convolutions) and the executed.
    assert result["jax"]["model_flops_forward"] > 0 and result["jax"]["flops_forward"] > 0
