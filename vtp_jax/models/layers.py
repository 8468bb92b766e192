"""Channels-last (NDHWC) 3D building blocks shared by V2V, the VTP head and the PRN.

All blocks take ``x`` of shape [B, X, Y, Z, C] and an optional ``mask`` [B] that selects
the rows whose statistics BatchNorm may use (PROTOCOLS.md 3.10: the reference runs the
pose head only on valid proposals, so BN statistics come from valid proposals only).

BatchNorm semantics follow PyTorch training: momentum 0.9 in Flax terms (torch 0.1),
eps 1e-5, biased batch variance for normalisation; running statistics live in the
``"batch_stats"`` collection. PyTorch updates ``running_var`` with the *unbiased*
variance; ``MaskedBatchNorm(unbiased_running_var=True)`` reproduces that, the default
(False) matches ``flax.linen.BatchNorm``.
"""

import math
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from vtp_jax.models import kernel_cache
from vtp_jax.ops import conv3d as conv3d_ops


Initializer = Callable[..., jax.Array]

# nn.Conv default (lecun normal) is replaced by the caller where the reference differs.
DEFAULT_KERNEL_INIT = nn.initializers.lecun_normal()


class MaskedBatchNorm(nn.Module):
    """BatchNorm over all axes but the last, with statistics from masked rows only.

    Attributes:
      momentum: running-average decay (0.9 == torch momentum 0.1).
      epsilon: variance epsilon.
      axis_name: optional vmap/pmap axis name over which the masked sums and counts are
        pooled (e.g. the frame-batch axis of an ``nn.vmap``), giving one set of
        statistics for the whole batch.
      unbiased_running_var: update ``var`` with n/(n-1) x the batch variance (PyTorch).
      scale_init: initial value of the learned scale (1: PyTorch's and Flax's default).
    """

    momentum: float = 0.9
    epsilon: float = 1e-5
    axis_name: str | None = None
    unbiased_running_var: bool = False
    scale_init: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None, *,
                 train: bool) -> jax.Array:
        """Normalises ``x`` [B, ..., C]; ``mask`` [B] bool (None: all rows).

        In training, rows where ``mask`` is False neither enter the statistics nor
        change other rows' outputs (their own output is normalised with the valid rows'
        statistics and should be discarded by the caller). With no valid row at all,
        the running statistics are used and left unchanged.
        """
        features = x.shape[-1]
        scale = self.param("scale", nn.initializers.constant(self.scale_init), (features,),
                           jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (features,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", jnp.zeros, (features,), jnp.float32)
        ra_var = self.variable("batch_stats", "var", jnp.ones, (features,), jnp.float32)
        if mask is not None and (mask.ndim != 1 or mask.shape[0] != x.shape[0]):
            raise ValueError(f"MaskedBatchNorm (vtp_jax/models/layers.py): mask must be [B] "
                             f"with B = {x.shape[0]}, got shape {mask.shape}")
        if not train:
            mean, var = ra_mean.value, ra_var.value
        else:
            xf = x.astype(jnp.float32)
            rows = jnp.ones(x.shape[0], bool) if mask is None else mask
            weight = rows.astype(jnp.float32).reshape((-1,) + (1,) * (x.ndim - 1))  # [B,1..]
            axes = tuple(range(x.ndim - 1))
            bshape = (1,) * (x.ndim - 1) + (features,)
            per_row = float(math.prod(x.shape[1:-1]))
            count = jnp.sum(rows.astype(jnp.float32)) * per_row
            total = jnp.sum(xf * weight, axis=axes)  # [C]
            if self.axis_name is not None:
                count, total = jax.lax.psum((count, total), self.axis_name)
            safe = jnp.maximum(count, 1.0)
            mean = total / safe  # [C]
            # Two-pass variance: no E[x^2] - E[x]^2 round-off.
            centred = (xf - mean.reshape(bshape)) * weight
            sq = jnp.sum(centred * centred, axis=axes)  # [C]
            if self.axis_name is not None:
                sq = jax.lax.psum(sq, self.axis_name)
            var = sq / safe  # [C]
            has_rows = count > 0
            mean = jnp.where(has_rows, mean, ra_mean.value)
            var = jnp.where(has_rows, var, ra_var.value)
            if not self.is_initializing():
                stat_var = var * (safe / jnp.maximum(safe - 1.0, 1.0)) \
                    if self.unbiased_running_var else var
                m = self.momentum
                ra_mean.value = jnp.where(has_rows, m * ra_mean.value + (1 - m) * mean,
                                          ra_mean.value)
                ra_var.value = jnp.where(has_rows, m * ra_var.value + (1 - m) * stat_var,
                                         ra_var.value)
        bshape = (1,) * (x.ndim - 1) + (features,)
        mul = (jax.lax.rsqrt(var + self.epsilon) * scale).reshape(bshape)
        y = (x - mean.reshape(bshape)) * mul + bias.reshape(bshape)
        return y.astype(x.dtype)


def torch_kernel_init() -> Initializer:
    """PyTorch's default conv/linear weight init: kaiming_uniform(a=sqrt(5)).

    That is U(-b, b) with b = sqrt(1 / fan_in) == variance_scaling(1/3, fan_in, uniform).
    """
    return nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def torch_bias_init(fan_in: int) -> Initializer:
    """PyTorch's default bias init U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / float(fan_in) ** 0.5
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(
        key, shape, dtype, -bound, bound)


def _conv_inits(init: str, in_features: int, kernel_size: int):
    """(kernel_init, bias_init) of ``conv3d``'s ``init``."""
    if init == "v2v":
        return nn.initializers.normal(0.001), nn.initializers.zeros
    if init == "torch":
        return torch_kernel_init(), torch_bias_init(in_features * kernel_size ** 3)
    raise ValueError(f"conv3d (vtp_jax/models/layers.py): init must be 'v2v' or 'torch', "
                     f"got {init!r}")


def conv3d(features: int, kernel_size: int, in_features: int, *, init: str,
           name: str | None = None, matmul_dtype: str = "float32",
           point_groups: int = 1) -> nn.Conv:
    """A stride-1, 'same'-padded Conv3d with bias under one of the reference inits.

    ``init``: "v2v" (weights N(0, 0.001), bias 0: VoxelPose V2V) or "torch" (PyTorch
    defaults: kaiming_uniform(a=sqrt(5)) weights, U(+-1/sqrt(fan_in)) bias: VTP).
    ``matmul_dtype="bfloat16"`` runs wide convolutions as bfloat16 products
    (``vtp_jax.ops.conv3d.conv_general_dilated_in``). ``point_groups``: see
    ``vtp_jax.ops.winograd.conv3x3`` (> 1 only where nothing runs beside the conv).
    """
    kernel_init, bias_init = _conv_inits(init, in_features, kernel_size)
    # The unfolded conv (with its own backward) is the same convolution, several times
    # faster on CPU (vtp_jax/ops/conv3d.py); FFT and Winograd convs can reuse their
    # transformed kernels at inference (vtp_jax/models/kernel_cache.py).
    return nn.Conv(features, (kernel_size,) * 3, padding="SAME", kernel_init=kernel_init,
                   bias_init=bias_init, name=name,
                   conv_general_dilated_cls=kernel_cache.conv_cls(matmul_dtype, point_groups))


class Conv3DBlock(nn.Module):
    """Conv3d(k, stride 1, 'same') + BN + ReLU (``Basic3DBlock``)."""

    features: int
    kernel_size: int = 3
    weight_init: str = "v2v"  # "v2v" or "torch", see conv3d
    bn_axis_name: str | None = None
    bn_scale_init: float = 1.0
    matmul_dtype: str = "float32"  # see conv3d
    point_groups: int = 1  # see conv3d

    @nn.compact
    def __call__(self, x, mask=None, *, train: bool):
        """``x``: [B, X, Y, Z, C], or a list of such arrays, the channel parts of one input
        (``ConcatConv3d``: the same block as on their concatenation)."""
        if isinstance(x, (list, tuple)):
            x = ConcatConv3d(self.features, self.kernel_size, weight_init=self.weight_init,
                             matmul_dtype=self.matmul_dtype, point_groups=self.point_groups,
                             name="Conv_0")(x)
        else:
            x = conv3d(self.features, self.kernel_size, x.shape[-1], init=self.weight_init,
                       matmul_dtype=self.matmul_dtype, point_groups=self.point_groups)(x)
        x = MaskedBatchNorm(axis_name=self.bn_axis_name, scale_init=self.bn_scale_init)(
            x, mask, train=train)
        return nn.relu(x)


class ConcatConv3d(nn.Module):
    """``conv3d`` of the channel concatenation of ``parts`` [B, X, Y, Z, C_i], with the
    parameters of ``conv3d`` on it ("kernel" [k, k, k, sum C_i, O], "bias" [O], the same
    initial values under the same name).

    Where ``conv3d_ops.convolves_parts_apart`` says so (every part's conv in the
    Winograd domain, a thin output: the VTP decoder's [conv | transformer] input) it is
    the sum of one conv per part over that part's slice of the kernel, which skips the
    concatenated copy; otherwise the conv of the concatenation. Either way each conv is
    a ``KernelCachingConv``, so the transformed kernels can be cached for inference."""

    features: int
    kernel_size: int = 3
    weight_init: str = "v2v"  # "v2v" or "torch", see conv3d
    matmul_dtype: str = "float32"  # see conv3d
    point_groups: int = 1  # see conv3d

    @nn.compact
    def __call__(self, parts):
        in_features = sum(part.shape[-1] for part in parts)
        kernel_init, bias_init = _conv_inits(self.weight_init, in_features, self.kernel_size)
        kernel = self.param("kernel", kernel_init,
                            (self.kernel_size,) * 3 + (in_features, self.features))
        bias = self.param("bias", bias_init, (self.features,)).reshape(1, 1, 1, 1, -1)
        conv = kernel_cache.conv_cls(self.matmul_dtype, self.point_groups)
        args = ((1, 1, 1), "SAME", (1, 1, 1), (1, 1, 1), ("NDHWC", "DHWIO", "NDHWC"))
        if not conv3d_ops.convolves_parts_apart(parts, kernel, matmul_dtype=self.matmul_dtype):
            return conv()(jnp.concatenate(parts, axis=-1), kernel, *args) + bias
        out = bias
        for part, part_kernel in zip(parts, conv3d_ops.part_kernels(parts, kernel)):
            out = conv()(part, part_kernel, *args) + out
        return out


class Res3DBlock(nn.Module):
    """conv3-BN-ReLU-conv3-BN plus skip (identity or conv1+BN), then ReLU."""

    features: int
    weight_init: str = "v2v"  # "v2v" or "torch", see conv3d
    bn_axis_name: str | None = None
    matmul_dtype: str = "float32"  # see conv3d
    point_groups: int = 1  # see conv3d

    @nn.compact
    def __call__(self, x, mask=None, *, train: bool):
        bn = lambda: MaskedBatchNorm(axis_name=self.bn_axis_name)  # noqa: E731
        in_features = x.shape[-1]
        kw = dict(init=self.weight_init, matmul_dtype=self.matmul_dtype,
                  point_groups=self.point_groups)
        res = conv3d(self.features, 3, in_features, **kw)(x)
        res = nn.relu(bn()(res, mask, train=train))
        res = conv3d(self.features, 3, self.features, **kw)(res)
        res = bn()(res, mask, train=train)
        if in_features == self.features:
            skip = x
        else:
            skip = conv3d(self.features, 1, in_features, init=self.weight_init)(x)
            skip = bn()(skip, mask, train=train)
        return nn.relu(res + skip)


class MaxPool3D(nn.Module):
    """Max-pool with kernel == stride (``Pool3DBlock``)."""

    window: int = 2

    def __call__(self, x):
        return nn.max_pool(x, (self.window,) * 3, strides=(self.window,) * 3, padding="VALID")


class _ConvTranspose2x(nn.Module):
    """``nn.ConvTranspose(features, (2, 2, 2), strides=(2, 2, 2), padding="VALID")`` with
    the same parameters (kernel [2, 2, 2, C, O], bias [O]), computed by
    ``ops.conv3d.conv_transpose_2x`` (an einsum instead of a dilated conv)."""

    features: int
    kernel_init: Callable
    bias_init: Callable

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", self.kernel_init, (2, 2, 2, x.shape[-1], self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        bias = bias.reshape((1,) * (x.ndim - 1) + (-1,))  # explicit broadcast
        return conv3d_ops.conv_transpose_2x(x, kernel) + bias


class Deconv3DBlock(nn.Module):
    """ConvTranspose3d(k2, s2) + BN + ReLU (``Upsample3DBlock``): doubles X, Y, Z."""

    features: int
    weight_init: str = "v2v"  # "v2v" or "torch", see conv3d
    bn_axis_name: str | None = None

    @nn.compact
    def __call__(self, x, mask=None, *, train: bool):
        if self.weight_init == "v2v":
            kernel_init, bias_init = nn.initializers.normal(0.001), nn.initializers.zeros
        else:
            # torch ConvTranspose fan_in is computed on the (in, out, k, k, k) weight: out*k^3.
            kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_out", "uniform")
            bias_init = torch_bias_init(self.features * 8)
        x = _ConvTranspose2x(self.features, kernel_init, bias_init, name="ConvTranspose_0")(x)
        x = MaskedBatchNorm(axis_name=self.bn_axis_name)(x, mask, train=train)
        return nn.relu(x)


def count_params(tree: Any) -> int:
    """Number of scalars in a (possibly abstract, e.g. ``jax.eval_shape``) pytree."""
    return sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree))
