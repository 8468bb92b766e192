"""Tests of vtp_jax.geometry.transforms: the isotropic letterbox of PROTOCOLS.md 1.3,
checked against the table and against cv2 affine maps built like VoxelPose's."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtp_jax.geometry.transforms import heatmap_to_image, image_to_heatmap, letterbox_scale


# (orig W, H), (input W, H), (heatmap W, H), s from PROTOCOLS.md 1.3.
TABLE = [
    ((1032, 776), (800, 608), (200, 152), 0.7752),  # Shelf
    ((360, 288), (800, 640), (200, 160), 2.222),  # Campus
    ((1920, 1080), (960, 512), (240, 128), 0.4741),  # Panoptic
]


def voxelpose_affine(image_wh, input_wh) -> np.ndarray:
    """VoxelPose get_scale + get_affine_transform(center, scale, rot=0, size) via cv2."""
    w, h = image_wh
    w_in, h_in = input_wh
    if w / w_in < h / h_in:
        w_pad = h / h_in * w_in
    else:
        w_pad = w
    center = np.array([w / 2, h / 2], np.float32)
    src_dir = np.array([0, -0.5 * w_pad], np.float32)
    dst_dir = np.array([0, -0.5 * w_in], np.float32)
    src = np.stack([center, center + src_dir, np.zeros(2, np.float32)])
    dst = np.stack([np.array([w_in * 0.5, h_in * 0.5]), np.array([w_in * 0.5, h_in * 0.5]) +
                    dst_dir, np.zeros(2)]).astype(np.float32)
    for pts in (src, dst):  # third point: the second rotated by 90 degrees about the first
        d = pts[0] - pts[1]
        pts[2] = pts[1] + np.array([-d[1], d[0]], np.float32)
    return cv2.getAffineTransform(src, dst)


@pytest.mark.parametrize("image_wh, input_wh, heatmap_wh, s", TABLE)
def test_letterbox_scale_table(image_wh, input_wh, heatmap_wh, s):
    value = letterbox_scale(image_wh, input_wh)
    assert isinstance(value, float)
    assert abs(value - s) < 1e-4 if s != 2.222 else abs(value - 20 / 9) < 1e-9
    traced = jax.jit(lambda wh: letterbox_scale(wh, input_wh))(jnp.asarray(image_wh, jnp.float32))
    np.testing.assert_allclose(float(traced), value, rtol=1e-6)


@pytest.mark.parametrize("image_wh, input_wh, heatmap_wh, s", TABLE)
def test_image_to_heatmap_matches_voxelpose_affine(image_wh, input_wh, heatmap_wh, s):
    rng = np.random.default_rng(0)
    uv = rng.uniform([-10, -10], [image_wh[0] + 10, image_wh[1] + 10], size=(50, 2))
    trans = voxelpose_affine(image_wh, input_wh)
    uv_in = uv @ trans[:, :2].T + trans[:, 2][None]
    expected = uv_in * (np.array(heatmap_wh) / np.array(input_wh))[None]
    got = image_to_heatmap(jnp.asarray(uv, jnp.float32), jnp.asarray(image_wh, jnp.float32),
                           input_wh, heatmap_wh)
    np.testing.assert_allclose(np.asarray(got), expected, atol=2e-3)
    # The image centre maps to the heatmap centre; padding is symmetric.
    centre = image_to_heatmap(jnp.asarray(image_wh, jnp.float32)[None] / 2,
                              jnp.asarray(image_wh, jnp.float32), input_wh, heatmap_wh)
    np.testing.assert_allclose(np.asarray(centre)[0], np.array(heatmap_wh) / 2, atol=1e-4)


@pytest.mark.parametrize("image_wh, input_wh, heatmap_wh, s", TABLE)
def test_heatmap_to_image_inverts(image_wh, input_wh, heatmap_wh, s):
    wh = jnp.asarray(image_wh, jnp.float32)
    uv = jax.random.uniform(jax.random.key(1), (3, 7, 2)) * wh[None, None]
    fwd = jax.jit(image_to_heatmap, static_argnums=(2, 3))(uv, wh, input_wh, heatmap_wh)
    np.testing.assert_allclose(np.asarray(fwd),
                               np.asarray(image_to_heatmap(uv, wh, input_wh, heatmap_wh)),
                               rtol=1e-6, atol=1e-4)
    back = heatmap_to_image(fwd, wh, input_wh, heatmap_wh)
    np.testing.assert_allclose(np.asarray(back), np.asarray(uv), atol=1e-3)
    batched = jax.vmap(image_to_heatmap, in_axes=(0, None, None, None))(uv, wh, input_wh,
                                                                       heatmap_wh)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(fwd), atol=1e-4)


def test_transforms_bad_input():
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        image_to_heatmap(jnp.zeros((4, 3)), jnp.array([10.0, 10.0]), (8, 8), (4, 4))
    with pytest.raises(ValueError, match="image_wh"):
        heatmap_to_image(jnp.zeros((4, 2)), jnp.array([10.0, 10.0, 1.0]), (8, 8), (4, 4))
    with pytest.raises(ValueError, match="positive"):
        letterbox_scale((0, 10), (8, 8))
