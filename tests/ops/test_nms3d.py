"""Tests for vtp_jax.ops.nms3d."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.ops.nms3d import max_pool_nms, nms_topk


GRID = VoxelGrid(center_mm=(450.0, -320.0, 800.0), size_mm=(8000.0, 8000.0, 2000.0),
                 shape=(12, 10, 6))


def _reference(volume, grid, k, threshold):
    pooled = scipy.ndimage.maximum_filter(volume, size=3, mode="constant", cval=-np.inf)
    nms = volume * (volume == pooled)
    flat = nms.reshape(-1)
    order = np.argsort(-flat, kind="stable")[:k]
    index = np.stack(np.unravel_index(order, grid.shape), axis=-1)
    centers = np.stack([
        index[:, a] / (grid.shape[a] - 1) * grid.size_mm[a] + grid.center_mm[a]
        - grid.size_mm[a] / 2 for a in range(3)], axis=-1)
    return nms, centers, flat[order], flat[order] > threshold, index


def test_known_peaks_recovered():
    volume = np.zeros(GRID.shape, np.float32)
    peaks = {(2, 3, 1): 0.9, (9, 7, 4): 0.6, (5, 0, 5): 0.3, (3, 3, 1): 0.5}
    for idx, value in peaks.items():
        volume[idx] = value
    centers, scores, valid, index = nms_topk(jnp.asarray(volume), GRID, k=4, threshold=0.35)
    # (3, 3, 1) neighbours the 0.9 peak and is suppressed.
    np.testing.assert_array_equal(index[:3], [(2, 3, 1), (9, 7, 4), (5, 0, 5)])
    np.testing.assert_allclose(scores, [0.9, 0.6, 0.3, 0.0])
    np.testing.assert_array_equal(valid, [True, True, False, False])
    np.testing.assert_allclose(centers[0], GRID.voxel_to_world(jnp.asarray([2, 3, 1])))
    # A proposal is exactly a grid node.
    np.testing.assert_allclose(centers[1], GRID.coordinates_mm()[9, 7, 4], atol=1e-3)


def test_matches_scipy_reference(getkey):
    volume = np.asarray(jax.random.uniform(getkey(), GRID.shape))
    nms_ref, centers_ref, scores_ref, valid_ref, index_ref = _reference(volume, GRID, 10, 0.5)
    np.testing.assert_array_equal(max_pool_nms(jnp.asarray(volume)), nms_ref)
    centers, scores, valid, index = jax.jit(
        lambda v: nms_topk(v, GRID, k=10, threshold=0.5))(jnp.asarray(volume))
    np.testing.assert_array_equal(index, index_ref)
    np.testing.assert_allclose(scores, scores_ref)
    np.testing.assert_array_equal(valid, valid_ref)
    np.testing.assert_allclose(centers, centers_ref, atol=1e-2)
    eager = nms_topk(jnp.asarray(volume), GRID, k=10, threshold=0.5)
    np.testing.assert_array_equal(eager[3], index)


def test_vmap_equals_loop(getkey):
    volumes = jax.random.uniform(getkey(), (3, *GRID.shape))
    batched = jax.jit(jax.vmap(lambda v: nms_topk(v, GRID, k=5)))(volumes)
    for i in range(3):
        single = nms_topk(volumes[i], GRID, k=5)
        for b, s in zip(batched, single):
            np.testing.assert_allclose(b[i], s)


def test_no_retrace(getkey):
    traces = []

    @jax.jit
    def fn(v):
        traces.append(1)
        return nms_topk(v, GRID, k=10)

    for _ in range(3):
        jax.block_until_ready(fn(jax.random.uniform(getkey(), GRID.shape)))
    assert len(traces) == 1


def test_bad_input_raises():
    with pytest.raises(ValueError, match="grid.shape"):
        nms_topk(jnp.zeros((12, 10)), GRID)
    with pytest.raises(ValueError, match="k must be"):
        nms_topk(jnp.zeros(GRID.shape), GRID, k=0)
