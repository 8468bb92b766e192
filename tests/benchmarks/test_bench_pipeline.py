"""bench_pipeline's choice of a threshold that leaves exactly N proposals valid."""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_pipeline  # noqa: E402

SCORES = np.array([3.9951962e-07, 3.9775043e-07, 3.9355666e-07, 3.8602167e-07],
                  np.float32)  # an untrained CPN's top scores: tiny and close


@pytest.mark.parametrize("valid", [0, 1, 2, 3, 4])
def test_threshold_leaves_exactly_the_best_n_valid(valid):
    threshold = bench_pipeline.valid_threshold(SCORES, valid)
    # The frame compares float32 scores with the threshold as float32.
    assert int(np.sum(SCORES > np.float32(threshold))) == valid
    if valid == len(SCORES):
        assert threshold == float("-inf")


def test_ties_and_counts_out_of_range_are_refused():
    with pytest.raises(SystemExit, match="scores 2 and 3 tie"):
        bench_pipeline.valid_threshold(np.array([3.0, 2.0, 2.0, 1.0]), 2)
    with pytest.raises(SystemExit, match=r"--valid must be in \[0, 4\], got 5"):
        bench_pipeline.valid_threshold(SCORES, 5)
