"""Tests for vtp_jax.ops.soft_argmax."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.ops.soft_argmax import soft_argmax


GRID = VoxelGrid(center_mm=(100.0, -200.0, 800.0), size_mm=(2000.0, 1600.0, 1200.0),
                 shape=(6, 5, 4))


def _numpy_soft_argmax(volume, grid, center, beta):
    axes = [np.linspace(-s / 2, s / 2, n) + c
            for s, n, c in zip(grid.size_mm, grid.shape, center)]
    out = np.zeros((volume.shape[0], 3))
    for j in range(volume.shape[0]):
        logits = beta * volume[j].astype(np.float64)
        w = np.exp(logits - logits.max())
        w /= w.sum()
        for ix, iy, iz in np.ndindex(*grid.shape):
            out[j] += w[ix, iy, iz] * np.array([axes[0][ix], axes[1][iy], axes[2][iz]])
    return out


def test_delta_volume_gives_exact_voxel():
    volume = np.zeros((3, *GRID.shape), np.float32)
    picks = [(0, 0, 0), (5, 4, 3), (2, 1, 3)]
    for j, idx in enumerate(picks):
        volume[j][idx] = 1.0
    out = soft_argmax(jnp.asarray(volume), GRID, beta=100.0)
    expected = jax.vmap(GRID.voxel_to_world)(jnp.asarray(picks, jnp.float32))
    # exp(-100) weights of the other voxels are below float32 resolution.
    np.testing.assert_allclose(out, expected, atol=1e-3)


def test_matches_numpy_reference_and_traced_center(getkey):
    volume = jax.random.uniform(getkey(), (4, *GRID.shape))
    center = jnp.asarray([-50.0, 30.0, 900.0])
    fn = jax.jit(lambda v, c: soft_argmax(v, GRID, center_mm=c, beta=7.0))
    out = fn(volume, center)
    expected = _numpy_soft_argmax(np.asarray(volume), GRID, np.asarray(center), 7.0)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-2)
    np.testing.assert_allclose(soft_argmax(volume, GRID, center_mm=center, beta=7.0), out,
                               rtol=1e-6, atol=1e-3)


def test_vmap_equals_loop(getkey):
    volumes = jax.random.uniform(getkey(), (3, 2, *GRID.shape))
    centers = jax.random.normal(getkey(), (3, 3)) * 100.0
    batched = jax.vmap(lambda v, c: soft_argmax(v, GRID, center_mm=c))(volumes, centers)
    for i in range(3):
        np.testing.assert_allclose(batched[i], soft_argmax(volumes[i], GRID, center_mm=centers[i]),
                                   rtol=1e-6, atol=1e-3)


def test_gradients():
    with jax.enable_x64(True):
        grid = VoxelGrid(center_mm=(0.0, 0.0, 0.0), size_mm=(2.0, 2.0, 2.0), shape=(3, 3, 2))
        volume = jnp.asarray(np.random.default_rng(0).uniform(size=(2, 3, 3, 2)), jnp.float64)
        check_grads(jax.jit(lambda v: soft_argmax(v, grid, beta=3.0)), (volume,), order=1,
                    modes=("fwd", "rev"))


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="grid.shape"):
        soft_argmax(jnp.zeros((2, 6, 5, 3)), GRID)
