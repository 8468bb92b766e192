"""Independent groups of work, the form in which XLA's CPU runtime uses more than one core
for small matrix products.

Why: XLA's CPU runtime runs one batched dot (the attention's [64 x 32] x [32 x 128]
products per bucket, Winograd's per-point [tiles, C] x [C, O] products) on one thread.
Its thunk executor runs independent thunks on other workers, but only hands work over
when more than ``EXECUTOR_SPLIT_THRESHOLD`` thunks are ready at once
(``ThunkExecutor::Execute`` / ``ExecuteSession::kSplitThreshold`` in
xla/backends/cpu/runtime/). Work written as more groups than that, each its own
products, therefore runs on two cores: 16 independent [8 x (64x32 @ 32x128)] dots took
1.9 ms on the 2-core AMD EPYC against 3.5 ms for the one [128 x ...] dot, while 2 to 8
groups ran no faster than one (benchmarks/RESULTS.md, session 10).
"""

# Ready thunks XLA's CPU executor keeps on the calling thread (kSplitThreshold = 8).
EXECUTOR_SPLIT_THRESHOLD = 8
# The fewest groups that can run concurrently.
MIN_PARALLEL_GROUPS = EXECUTOR_SPLIT_THRESHOLD + 1


def group_bounds(n: int, groups: int) -> list[int]:
    """The ``groups + 1`` boundaries of ``groups`` near-equal consecutive ranges of n."""
    return [n * i // groups for i in range(groups + 1)]


def group_ranges(n: int, groups: int) -> list[tuple[int, int]]:
    """[start, stop) of ``min(groups, n)`` (at least one) near-equal consecutive ranges
    of n."""
    bounds = group_bounds(n, max(1, min(groups, n)))
    return list(zip(bounds[:-1], bounds[1:]))
