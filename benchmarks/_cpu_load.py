"""How much CPU time other processes took while a benchmark ran, to discard disturbed runs.

The machines these benchmarks run on are shared, and a 2-core host slowed by another
process for part of a run skews a median and, worse, the ratio of a pair of runs. Linux
counts every CPU's busy time in ``/proc/stat`` (user, nice, system, irq, softirq and
steal, the time the hypervisor gave this VM's CPUs to someone else) and this process's
own time, all its threads, in ``/proc/self/stat``, both in clock ticks (``SC_CLK_TCK``,
100 per second). Busy time that is not this process's is foreign: other processes,
kernel threads, other VMs. A child process of ours counts as foreign too (its time is
not in our utime and stime).

Resolution: the system's count is sampled at every tick while the process's is scaled to
its exact run time, so over any interval the two differ by a tick or two even on an idle
machine. An interval therefore counts as disturbed only when its foreign time exceeds
both ``MIN_FOREIGN_TICKS`` and ``MAX_FOREIGN_SHARE`` of the CPU time the interval had,
and the rounds of the small presets, a few ms each, are judged in blocks of consecutive
rounds lasting at least ``MIN_BLOCK_S`` (``_timing.alternate``), not one by one.
"""

import dataclasses
import os

# Above this share of the interval's CPU time (CPUs x wall time), foreign work disturbed it.
MAX_FOREIGN_SHARE = 0.05
# Foreign ticks that rounding alone can produce over an interval (one per CPU).
MIN_FOREIGN_TICKS = 2
# Shortest interval judged: 0.25 s on 2 CPUs has 50 ticks, so a process that takes a
# whole CPU for a quarter of it (6 ticks) stands out of the rounding.
MIN_BLOCK_S = 0.25

PROC_STAT = "/proc/stat"
PROC_SELF_STAT = "/proc/self/stat"


@dataclasses.dataclass(frozen=True)
class CpuCounters:
    """Cumulative clock ticks: all CPUs' busy time and this process's own CPU time."""

    busy_ticks: int
    own_ticks: int


def clock_ticks_per_s() -> int:
    """``SC_CLK_TCK``, the unit of /proc's CPU times (100 on Linux)."""
    try:
        return int(os.sysconf("SC_CLK_TCK"))
    except (AttributeError, ValueError, OSError):
        return 100


def parse_busy_ticks(proc_stat_text: str) -> int:
    """Busy ticks of all CPUs from /proc/stat's first ("cpu") line: user + nice + system +
    irq + softirq + steal (not idle, iowait, or guest time, which user already holds)."""
    fields = proc_stat_text.split("\n", 1)[0].split()
    if len(fields) < 9 or fields[0] != "cpu":
        raise ValueError(f"{PROC_STAT}: expected a first line 'cpu user nice system idle "
                         f"iowait irq softirq steal ...', got {fields[:9]}")
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(f) for f in fields[1:9])
    return user + nice + system + irq + softirq + steal


def parse_own_ticks(proc_self_stat_text: str) -> int:
    """utime + stime of /proc/self/stat (fields 14 and 15; the command name, field 2, may
    hold spaces, so fields are counted after its closing parenthesis)."""
    after_name = proc_self_stat_text.rsplit(")", 1)[-1].split()
    if len(after_name) < 13:
        raise ValueError(f"{PROC_SELF_STAT}: expected at least 15 fields, got "
                         f"{len(after_name) + 2}")
    return int(after_name[11]) + int(after_name[12])


def read_counters() -> CpuCounters | None:
    """The current counters, or None where /proc is absent or unreadable (not Linux)."""
    try:
        with open(PROC_STAT) as f:
            busy = parse_busy_ticks(f.read())
        with open(PROC_SELF_STAT) as f:
            own = parse_own_ticks(f.read())
    except (OSError, ValueError):
        return None
    return CpuCounters(busy, own)


def foreign_cpu_s(before: CpuCounters, after: CpuCounters) -> float:
    """CPU seconds that were busy between two readings but not in this process."""
    ticks = (after.busy_ticks - before.busy_ticks) - (after.own_ticks - before.own_ticks)
    return max(ticks, 0) / clock_ticks_per_s()


def disturbed(foreign_s: float, wall_s: float, cpus: int, *,
              max_share: float = MAX_FOREIGN_SHARE,
              min_ticks: int = MIN_FOREIGN_TICKS) -> bool:
    """Whether ``foreign_s`` CPU seconds of other work during ``wall_s`` seconds on
    ``cpus`` CPUs is more than rounding and more than ``max_share`` of the capacity."""
    return (foreign_s > min_ticks / clock_ticks_per_s()
            and foreign_s > max_share * cpus * wall_s)
