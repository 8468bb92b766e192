"""Transformed kernels of the FFT and Winograd convolutions, computed once for inference.

Why: a convolution that runs through the FFT (``vtp_jax.ops.fft_conv``: V2V's 7x7x7
front conv) first turns its kernel into a spectrum [C, O, Nx, Ny, Nz / 2 + 1], and one
that runs in the Winograd domain (``vtp_jax.ops.winograd``: the 3x3x3 convs of V2V and
of the VTP head) into a transformed kernel [mx + 2, my + 2, mz + 2, C, O]. Both depend on
the weights and the input's extent only, yet a jitted frame recomputes them for every
call: the spectrum ~100 ms of the CPN's ~650 ms forward at 80x80x20 (17 -> 16, a 200 MB
spectrum; benchmarks/RESULTS.md, session 12). The Winograd kernels cost the CPN ~16 ms of
kernel time (100 MB for its 16 convs), which already ran beside its first layers (no
measurable gain there), but the heads' proposal scan, which XLA does not hoist them out
of, recomputed them for every proposal: ~1.2 ms of a ~20 ms cpu-small head, 10 heads
1.04x faster cached (session 20). With them in the variables' ``"kernel_cache"``
collection, each call reads them instead.

Usage (inference with fixed weights)::

    variables = with_kernel_cache(model, variables, *example_args, train=False)
    out = model.apply(variables, *args, train=False)   # same outputs, kernels reused

The cache holds derived data: recompute it after the weights change (training steps
never pass or create it; ``training.experiment.make_predict_fn`` recomputes it when
handed new parameters). Gradients through a cached kernel stay exact (see
``fft_conv.conv3d_fft`` and ``winograd.conv3x3``), but only while it belongs to the
kernel it was computed from. ``init`` never stores it, so checkpoints hold none.
"""

import functools

import flax.linen as nn
import jax
import numpy as np

from vtp_jax.ops import conv3d as conv3d_ops
from vtp_jax.ops import fft_conv, winograd

KERNEL_CACHE = "kernel_cache"


class KernelCachingConv(nn.Module):
    """The ``conv_general_dilated`` of ``flax.linen.Conv`` (as its
    ``conv_general_dilated_cls``): ``conv3d_ops.conv_general_dilated_in(matmul_dtype,
    point_groups)``, with the FFT path's kernel spectrum ("spectrum") or the Winograd
    path's transformed kernel ("winograd_kernel") read from, or written to,
    ``"kernel_cache"``.

    It holds no parameters, so the parameter tree is that of a plain ``nn.Conv``."""

    matmul_dtype: str = "float32"
    point_groups: int = 1

    @nn.compact
    def __call__(self, lhs, rhs, window_strides, padding, lhs_dilation=None,
                 rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                 batch_group_count=1, precision=None, preferred_element_type=None):
        args = (lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                dimension_numbers, feature_group_count, batch_group_count)
        storing = self.is_mutable_collection(KERNEL_CACHE) and not self.is_initializing()
        pads = conv3d_ops.fft_pads(*args, preferred_element_type=preferred_element_type,
                                   matmul_dtype=self.matmul_dtype)
        if pads is not None:
            spectrum = self._cached("spectrum", storing,
                                    lambda: fft_conv.kernel_spectrum(lhs.shape, rhs, pads))
            if spectrum is not None:
                return fft_conv.conv3d_fft(lhs, rhs, pads, spectrum=spectrum)
        tiles = conv3d_ops.winograd_tiles(*args, preferred_element_type=preferred_element_type,
                                          matmul_dtype=self.matmul_dtype)
        if tiles is not None:
            u = self._cached("winograd_kernel", storing,
                             lambda: winograd.kernel_transform(rhs, tiles))
            if u is not None:
                return conv3d_ops.conv_general_dilated(
                    *args, precision, preferred_element_type,
                    point_groups=self.point_groups, winograd_kernel=u)
        return conv3d_ops.conv_general_dilated_in(self.matmul_dtype, self.point_groups)(
            *args, precision, preferred_element_type)

    def _cached(self, name: str, storing: bool, compute):
        """The cached ``name``, or, in a storing call, ``compute()`` stored under it;
        None if neither (the conv then transforms its kernel itself)."""
        if self.has_variable(KERNEL_CACHE, name):
            return self.get_variable(KERNEL_CACHE, name)
        if not storing:
            return None
        value = compute()
        self.put_variable(KERNEL_CACHE, name, value)
        return value


@functools.cache
def conv_cls(matmul_dtype: str, point_groups: int = 1):
    """``KernelCachingConv`` bound to ``matmul_dtype`` and ``point_groups`` (one object
    per pair, so equal ``nn.Conv`` modules compare equal)."""
    return functools.partial(KernelCachingConv, matmul_dtype=matmul_dtype,
                             point_groups=point_groups)


def with_kernel_cache(model: nn.Module, variables, *args, **kwargs):
    """``variables`` plus the ``"kernel_cache"`` of ``model``'s FFT and Winograd
    convolutions for inputs shaped as ``args`` (``model.apply(variables, *args,
    **kwargs)``; array keyword arguments are traced, the others static and hashable).
    Without such convolutions (another backend, small volumes) the variables come back
    unchanged.

    Only the cached kernels are computed: the rest of the model is traced but dead code
    to XLA. The jitted function is kept per model and static arguments, so new weights
    of the same model cost one run of the transforms (~0.1 s for the CPN), not a new
    trace.
    """
    dynamic = {k: v for k, v in kwargs.items() if isinstance(v, (jax.Array, np.ndarray))}
    static = tuple(sorted((k, v) for k, v in kwargs.items() if k not in dynamic))
    variables = {k: v for k, v in variables.items() if k != KERNEL_CACHE}
    out = _cache_fn(model, static)(variables, args, dynamic)
    return {**variables, KERNEL_CACHE: out} if out else variables


@functools.lru_cache(maxsize=16)
def _cache_fn(model: nn.Module, static: tuple):
    def transforms(variables, args, dynamic):
        _, mutated = model.apply(variables, *args, mutable=[KERNEL_CACHE], **dict(static),
                                 **dynamic)
        return mutated.get(KERNEL_CACHE, {})

    return jax.jit(transforms)
