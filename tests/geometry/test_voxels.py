"""Tests of vtp_jax.geometry.voxels.VoxelGrid: the linspace-with-endpoints convention,
x-slowest flattening, voxel <-> world conversions and spec validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtp_jax.geometry.voxels import VoxelGrid


GRID = VoxelGrid(center_mm=(450.0, -320.0, 800.0), size_mm=(8000.0, 6000.0, 2000.0),
                 shape=(5, 4, 3))


def test_axes_are_linspace_with_endpoints():
    axes = GRID.axes_mm()
    for a in range(3):
        c, s, n = GRID.center_mm[a], GRID.size_mm[a], GRID.shape[a]
        expected = np.linspace(-s / 2, s / 2, n) + c
        np.testing.assert_allclose(np.asarray(axes[a]), expected, atol=1e-3)
        assert np.isclose(np.asarray(axes[a])[-1] - np.asarray(axes[a])[0], s)
    assert GRID.pitch_mm == (2000.0, 2000.0, 1000.0)
    assert GRID.num_voxels == 60


def test_coordinates_flatten_x_slowest_z_fastest():
    coords = np.asarray(GRID.coordinates_mm())
    assert coords.shape == (5, 4, 3, 3)
    flat = coords.reshape(-1, 3)
    ax, ay, az = (np.asarray(a) for a in GRID.axes_mm())
    nx, ny, nz = GRID.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                np.testing.assert_allclose(flat[i * ny * nz + j * nz + k], [ax[i], ay[j], az[k]])


def test_voxel_world_round_trip_and_proposal_formula(getkey):
    idx = jax.random.uniform(getkey(), (20, 3)) * (jnp.asarray(GRID.shape, jnp.float32) - 1)[None]
    world = GRID.voxel_to_world(idx)
    # Reference proposal formula, in numpy: idx / (N - 1) * S + C - S / 2.
    n, s, c = (np.asarray(v, np.float64)[None] for v in (GRID.shape, GRID.size_mm, GRID.center_mm))
    expected = np.asarray(idx, np.float64) / (n - 1) * s + c - s / 2
    np.testing.assert_allclose(np.asarray(world), expected, atol=1e-3)
    np.testing.assert_allclose(np.asarray(GRID.world_to_voxel(world)), np.asarray(idx), atol=1e-5)
    # Integer indices land on the voxel centres of coordinates_mm.
    coords = np.asarray(GRID.coordinates_mm())
    np.testing.assert_allclose(np.asarray(GRID.voxel_to_world(jnp.array([4, 1, 2]))),
                               coords[4, 1, 2], atol=1e-3)


def test_traced_center_under_jit_and_vmap():
    centers = jnp.array([[0.0, 0.0, 0.0], [100.0, -50.0, 900.0]])
    cube = VoxelGrid((0.0, 0.0, 0.0), (2000.0, 2000.0, 2000.0), (4, 4, 4))
    coords = jax.jit(jax.vmap(cube.coordinates_mm))(centers)
    assert coords.shape == (2, 4, 4, 4, 3)
    for b in range(2):
        moved = cube.with_center(tuple(np.asarray(centers[b])))
        np.testing.assert_allclose(np.asarray(coords[b]), np.asarray(moved.coordinates_mm()),
                                   atol=1e-3)
        np.testing.assert_allclose(np.asarray(cube.voxel_to_world(jnp.zeros(3), centers[b])),
                                   np.asarray(centers[b]) - 1000.0, atol=1e-3)


def test_grid_is_hashable_static():
    same = VoxelGrid([450, -320, 800], [8000, 6000, 2000], [5, 4, 3])
    assert same == GRID and hash(same) == hash(GRID)
    f = jax.jit(lambda x, grid: x + grid.num_voxels, static_argnames="grid")
    assert int(f(jnp.int32(0), grid=GRID)) == 60


@pytest.mark.parametrize("kwargs, field", [
    (dict(center_mm=(0, 0), size_mm=(1, 1, 1), shape=(2, 2, 2)), "center_mm"),
    (dict(center_mm=(0, 0, 0), size_mm=(1, 1, 1), shape=(2, 1, 2)), "shape"),
    (dict(center_mm=(0, 0, 0), size_mm=(1, 1, 1), shape=(2, 2.5, 2)), "shape"),
    (dict(center_mm=(0, 0, 0), size_mm=(1, 0, 1), shape=(2, 2, 2)), "size_mm"),
    (dict(center_mm=(0, 0, 0), size_mm=(1, -3, 1), shape=(2, 2, 2)), "size_mm"),
    (dict(center_mm=(0, float("nan"), 0), size_mm=(1, 1, 1), shape=(2, 2, 2)), "center_mm"),
    (dict(center_mm=(0, 0, 0), size_mm=(1, float("inf"), 1), shape=(2, 2, 2)), "size_mm"),
])
def test_invalid_specs_raise(kwargs, field):
    with pytest.raises(ValueError, match=f"VoxelGrid.{field}"):
        VoxelGrid(**kwargs)


def test_conversions_strict_rank_promotion():
    idx = jnp.ones((4, 3))
    np.testing.assert_allclose(np.asarray(GRID.world_to_voxel(GRID.voxel_to_world(idx))),
                               np.ones((4, 3)), atol=1e-5)
