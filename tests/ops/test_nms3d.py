"""Tests for vtp_jax.ops.nms3d."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.ops.nms3d import max_pool_nms, nms_topk, refine_peaks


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


# A CPU-scale CPN grid: 300 x 300 x 200 mm pitch, near the Campus 40x40x12 grid's.
FINE = VoxelGrid(center_mm=(0.0, 0.0, 1000.0), size_mm=(3300.0, 2700.0, 2000.0),
                 shape=(12, 10, 11))


def _gaussian_volume(peaks_mm, sigma_mm=200.0):
    """Max over Gaussians of the CPN target form exp(-d^2 / 2 sigma^2) on FINE."""
    coords = np.asarray(FINE.coordinates_mm(), np.float64)  # [X, Y, Z, 3]
    d2 = ((coords[None] - np.asarray(peaks_mm)[:, None, None, None]) ** 2).sum(-1)
    return np.exp(-d2 / (2 * sigma_mm ** 2)).max(0).astype(np.float32)


def _polyfit_reference(volume, index):
    """Vertex of a least-squares parabola through the log scores (numpy polyfit)."""
    out = np.asarray(index, np.float64).copy()
    for k, idx in enumerate(np.asarray(index)):
        for a in range(3):
            if not 1 <= idx[a] <= volume.shape[a] - 2:
                continue
            values = []
            for d in (-1, 0, 1):
                j = idx.copy()
                j[a] += d
                values.append(np.log(volume[tuple(j)]))
            c2, c1, _ = np.polyfit([-1.0, 0.0, 1.0], values, 2)
            if c2 < 0:
                out[k, a] += np.clip(-c1 / (2 * c2), -0.5, 0.5)
    return out


def test_gaussian_refinement_recovers_sub_voxel_roots():
    pitch = np.asarray(FINE.pitch_mm)
    nodes = np.asarray(FINE.coordinates_mm())
    roots = np.stack([nodes[3, 4, 2] + [0.31, -0.22, 0.4] * pitch,
                      nodes[8, 6, 7] + [-0.45, 0.1, -0.05] * pitch])
    volume = _gaussian_volume(roots)
    plain, _, _, index = nms_topk(jnp.asarray(volume), FINE, k=2, threshold=0.1)
    refined, scores, valid, index_r = jax.jit(
        lambda v: nms_topk(v, FINE, k=2, threshold=0.1, refine="gaussian"))(jnp.asarray(volume))
    np.testing.assert_array_equal(index_r, index)  # the same proposals, moved
    order = np.argsort(np.asarray(index)[:, 0])
    np.testing.assert_allclose(np.asarray(refined)[order], roots, atol=2.0)  # mm
    assert np.abs(np.asarray(plain)[order] - roots).max() > 100  # nodes alone are off
    np.testing.assert_allclose(refine_peaks(jnp.asarray(volume), index),
                               _polyfit_reference(volume, np.asarray(index)), atol=1e-4)


def test_refinement_matches_polyfit_on_noisy_volumes_and_under_vmap(getkey):
    volumes = np.asarray(jax.random.uniform(getkey(), (3, *GRID.shape), minval=0.05))
    index = jax.vmap(lambda v: nms_topk(v, GRID, k=6)[3])(jnp.asarray(volumes))
    batched = jax.jit(jax.vmap(refine_peaks))(jnp.asarray(volumes), index)
    for i in range(3):
        np.testing.assert_allclose(batched[i], _polyfit_reference(volumes[i], index[i]),
                                   atol=1e-4)
        assert np.all(np.abs(np.asarray(batched[i]) - np.asarray(index[i])) <= 0.5 + 1e-6)


def test_refinement_keeps_nodes_at_borders_flat_tops_and_non_positive_scores():
    volume = np.zeros(GRID.shape, np.float32)
    volume[0, 4, 2], volume[1, 4, 2] = 0.9, 0.5  # x on the border: x stays
    volume[6, 4, 2] = 0.8  # zero neighbours: the log is undefined, nothing moves
    volume[9, 2, 3] = volume[9, 2, 2] = volume[9, 2, 4] = 0.7  # flat along z
    volume[8, 2, 3] = 0.3
    index = jnp.asarray([[0, 4, 2], [6, 4, 2], [9, 2, 3]])
    refined = np.asarray(refine_peaks(jnp.asarray(volume), index))
    np.testing.assert_array_equal(refined[:2], np.asarray(index[:2], np.float32))
    assert refined[2, 2] == 3.0 and refined[2, 0] == 9.0  # flat z, and x+1 neighbour is 0


def test_bad_input_raises():
    with pytest.raises(ValueError, match="grid.shape"):
        nms_topk(jnp.zeros((12, 10)), GRID)
    with pytest.raises(ValueError, match="k must be"):
        nms_topk(jnp.zeros(GRID.shape), GRID, k=0)
    with pytest.raises(ValueError, match="refine must be one of"):
        nms_topk(jnp.zeros(GRID.shape), GRID, refine="quadratic")
