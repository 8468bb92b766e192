"""Tests for vtp_jax.losses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from vtp_jax.losses import cpn_loss, pose_l1_loss


def test_cpn_loss_reference(getkey):
    pred, target = jax.random.normal(getkey(), (4, 3, 2)), jax.random.uniform(getkey(), (4, 3, 2))
    expected = np.mean((np.asarray(pred) - np.asarray(target)) ** 2)
    np.testing.assert_allclose(cpn_loss(pred, target), expected, rtol=1e-6)
    np.testing.assert_allclose(jax.jit(cpn_loss)(pred, target), expected, rtol=1e-6)
    with pytest.raises(ValueError, match="same shape"):
        cpn_loss(pred, target[:2])


def _l1_reference(pred, gt, vis, valid):
    losses = []
    for p in range(pred.shape[0]):
        if not valid[p]:
            continue
        total = 0.0
        for j in range(pred.shape[1]):
            for d in range(3):
                total += abs(pred[p, j, d] * vis[p, j] - gt[p, j, d] * vis[p, j])
        losses.append(total / (pred.shape[1] * 3))
    return np.mean(losses) if losses else 0.0


def test_pose_l1_loss_reference(getkey):
    pred = jax.random.normal(getkey(), (5, 4, 3)) * 100
    gt = jax.random.normal(getkey(), (5, 4, 3)) * 100
    vis = jax.random.bernoulli(getkey(), 0.7, (5, 4))
    valid = jnp.asarray([True, False, True, True, False])
    expected = _l1_reference(*(np.asarray(a) for a in (pred, gt, vis, valid)))
    np.testing.assert_allclose(pose_l1_loss(pred, gt, vis, valid), expected, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(pose_l1_loss)(pred, gt, vis, valid), expected, rtol=1e-5)
    # Padded rows hold garbage: no effect.
    noisy = pred.at[1].set(1e6)
    np.testing.assert_allclose(pose_l1_loss(noisy, gt, vis, valid), expected, rtol=1e-5)
    assert float(pose_l1_loss(pred, gt, vis, jnp.zeros(5, bool))) == 0.0
    with jax.enable_x64(True):
        p64, g64 = jnp.asarray(pred, jnp.float64) + 0.5, jnp.asarray(gt, jnp.float64)
        check_grads(jax.jit(lambda p: pose_l1_loss(p, g64, vis, valid)), (p64,), order=1,
                    modes=("rev",))


def test_pose_l1_loss_bad_shapes():
    with pytest.raises(ValueError, match="vis must be"):
        pose_l1_loss(jnp.zeros((2, 3, 3)), jnp.zeros((2, 3, 3)), jnp.zeros((2, 4)),
                     jnp.ones(2, bool))
