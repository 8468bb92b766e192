"""Tests for vtp_jax.ops.matching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtp_jax.ops.matching import match_proposals


def _reference(centers, gt, gt_valid, max_dist):
    index, valid = [], []
    for c in centers:
        best, best_d = -1, np.inf
        for p, (g, ok) in enumerate(zip(gt, gt_valid)):
            d = np.linalg.norm(c - g)
            if ok and d < best_d:
                best, best_d = p, d
        valid.append(best_d <= max_dist)
        index.append(best if best_d <= max_dist else -1)
    return np.array(index), np.array(valid)


def test_known_case_shared_gt_and_padding():
    centers = jnp.asarray([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [3000.0, 0, 0], [0, 0, 499.0],
                           [5000.0, 0, 0]])
    gt = jnp.asarray([[0.0, 0.0, 0.0], [3000.0, 400.0, 0.0], [5000.0, 0.0, 0.0]])
    gt_valid = jnp.asarray([True, True, False])  # the padded row is at proposal 4
    index, valid = match_proposals(centers, gt, gt_valid)
    np.testing.assert_array_equal(index, [0, 0, 1, 0, -1])
    np.testing.assert_array_equal(valid, [True, True, True, True, False])


def test_matches_reference_jit_vmap(getkey):
    centers = jax.random.normal(getkey(), (4, 10, 3)) * 1000.0
    gt = jax.random.normal(getkey(), (4, 5, 3)) * 1000.0
    gt_valid = jax.random.bernoulli(getkey(), 0.7, (4, 5))
    fn = jax.jit(jax.vmap(lambda c, g, v: match_proposals(c, g, v, max_dist_mm=800.0)))
    index, valid = fn(centers, gt, gt_valid)
    for b in range(4):
        ref_index, ref_valid = _reference(np.asarray(centers[b]), np.asarray(gt[b]),
                                          np.asarray(gt_valid[b]), 800.0)
        np.testing.assert_array_equal(index[b], ref_index)
        np.testing.assert_array_equal(valid[b], ref_valid)
        eager = match_proposals(centers[b], gt[b], gt_valid[b], max_dist_mm=800.0)
        np.testing.assert_array_equal(eager[0], index[b])


def test_no_valid_gt():
    index, valid = match_proposals(jnp.zeros((3, 3)), jnp.zeros((2, 3)), jnp.zeros(2, bool))
    np.testing.assert_array_equal(index, [-1, -1, -1])
    assert not bool(valid.any())


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="gt_roots_mm"):
        match_proposals(jnp.zeros((3, 3)), jnp.zeros((2, 2)), jnp.zeros(2, bool))
