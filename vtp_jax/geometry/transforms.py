"""Original-image <-> network-input <-> heatmap pixel transforms (isotropic letterbox).

VoxelPose/VTP (PROTOCOLS.md 1.3) resize every original image of size (W, H) to the
network input (W_in, H_in) with one isotropic scale about the image centre, padding
the shorter side (``get_scale`` + ``get_affine_transform`` with rot = 0):

    s = min(W_in / W, H_in / H)
    u_in = s (u - W / 2) + W_in / 2,      v_in = s (v - H / 2) + H_in / 2
    u_hm = u_in W_hm / W_in,              v_hm = v_in H_hm / H_in

Pixel coordinates follow ``vtp_jax.geometry.cameras`` (origin at the centre of the
top-left pixel). ``image_wh`` may be a traced array (``Camera.image_wh``); the
input and heatmap sizes are static Python pairs.
"""

import jax
import jax.numpy as jnp
import numpy as np


def _scale(image_wh, input_wh) -> jax.Array:
    image_wh = jnp.asarray(image_wh)
    in_w, in_h = float(input_wh[0]), float(input_wh[1])
    return jnp.minimum(in_w / image_wh[..., 0], in_h / image_wh[..., 1])


def letterbox_scale(image_wh, input_wh):
    """Isotropic scale from original-image pixels to network-input pixels.

    Args:
      image_wh: (W, H) original image size in px (numbers, or a possibly traced [2] array).
      input_wh: (W_in, H_in) network input size in px (static).

    Returns:
      s = min(W_in / W, H_in / H): a Python float for concrete inputs, a jax scalar
      when ``image_wh`` is traced. E.g. Shelf 1032x776 -> 800x608: 0.7752.

    References: VoxelPose ``get_scale`` / ``get_affine_transform`` (PROTOCOLS.md 1.3).
    """
    if isinstance(image_wh, jax.core.Tracer):
        return _scale(image_wh, input_wh)
    w, h = (float(x) for x in np.asarray(image_wh, np.float64).reshape(2))
    if not (w > 0 and h > 0):
        raise ValueError(f"letterbox_scale: image_wh must be positive (W, H) px, got {(w, h)}")
    return min(float(input_wh[0]) / w, float(input_wh[1]) / h)


def _check_uv(uv, image_wh, name):
    if uv.shape[-1:] != (2,):
        raise ValueError(f"{name}: uv must have shape [..., 2] (u, v), got {uv.shape}")
    if image_wh.shape != (2,):
        raise ValueError(f"{name}: image_wh must have shape [2] (W, H), got {image_wh.shape}")


def _row(a, ndim):
    """[2] -> [1, ..., 1, 2]: explicit broadcasting (rank promotion is an error here)."""
    return jnp.reshape(a, (1,) * (ndim - 1) + (2,))


def image_to_heatmap(uv, image_wh, input_wh, heatmap_wh) -> jax.Array:
    """Original-image pixels -> heatmap pixels.

    Args:
      uv: [..., 2] (u, v) original-image pixels.
      image_wh: [2] (W, H) original image size px (may be traced).
      input_wh: (W_in, H_in) network input size px (static).
      heatmap_wh: (W_hm, H_hm) heatmap size px (static).

    Returns:
      [..., 2] (u_hm, v_hm) heatmap pixels.

    References: PROTOCOLS.md 1.3 and 1.4 step 4.
    """
    uv = jnp.asarray(uv)
    image_wh = jnp.asarray(image_wh, uv.dtype)
    _check_uv(uv, image_wh, "image_to_heatmap")
    s = _scale(image_wh, input_wh)
    image_wh, input_wh_a = _row(image_wh, uv.ndim), _row(jnp.asarray(input_wh, uv.dtype), uv.ndim)
    ratio = _row(jnp.asarray(heatmap_wh, uv.dtype), uv.ndim) / input_wh_a  # heatmap px / input px
    uv_in = s * (uv - image_wh / 2) + input_wh_a / 2
    return uv_in * ratio


def heatmap_to_image(uv_hm, image_wh, input_wh, heatmap_wh) -> jax.Array:
    """Heatmap pixels -> original-image pixels (inverse of ``image_to_heatmap``).

    Args:
      uv_hm: [..., 2] (u_hm, v_hm) heatmap pixels.
      image_wh: [2] (W, H) original image size px (may be traced).
      input_wh: (W_in, H_in) network input size px (static).
      heatmap_wh: (W_hm, H_hm) heatmap size px (static).

    Returns:
      [..., 2] (u, v) original-image pixels.
    """
    uv_hm = jnp.asarray(uv_hm)
    image_wh = jnp.asarray(image_wh, uv_hm.dtype)
    _check_uv(uv_hm, image_wh, "heatmap_to_image")
    s = _scale(image_wh, input_wh)
    nd = uv_hm.ndim
    image_wh, input_wh_a = _row(image_wh, nd), _row(jnp.asarray(input_wh, uv_hm.dtype), nd)
    ratio = _row(jnp.asarray(heatmap_wh, uv_hm.dtype), nd) / input_wh_a
    uv_in = uv_hm / ratio
    return (uv_in - input_wh_a / 2) / s + image_wh / 2
