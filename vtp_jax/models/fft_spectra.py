"""Kernel spectra of the FFT convolutions, computed once for inference.

Why: a convolution that runs through the FFT (``vtp_jax.ops.fft_conv``: V2V's 7x7x7
front conv) first turns its kernel into a spectrum [C, O, Nx, Ny, Nz / 2 + 1]. That
depends on the weights and the input's extent only, yet a jitted frame recomputes it
for every call: ~100 ms of the CPN's ~650 ms forward at 80x80x20 (17 -> 16, a 200 MB
spectrum; benchmarks/RESULTS.md, session 12). With the spectra in the variables'
``"fft_spectra"`` collection, each call reads them instead.

Usage (inference with fixed weights)::

    variables = with_fft_spectra(model, variables, *example_args, train=False)
    out = model.apply(variables, *args, train=False)   # same outputs, spectra reused

The spectra are derived data: recompute them after the weights change (training steps
never pass or create them; ``training.experiment.make_predict_fn`` recomputes them when
handed new parameters). Gradients through a cached spectrum stay exact (see
``fft_conv.conv3d_fft``), but only while it belongs to the kernel it was computed from.
``init`` never stores them, so checkpoints hold none.
"""

import functools

import flax.linen as nn
import jax
import numpy as np

from vtp_jax.ops import conv3d as conv3d_ops
from vtp_jax.ops import fft_conv

FFT_SPECTRA = "fft_spectra"


class SpectrumCachingConv(nn.Module):
    """The ``conv_general_dilated`` of ``flax.linen.Conv`` (as its
    ``conv_general_dilated_cls``): ``conv3d_ops.conv_general_dilated_in(matmul_dtype,
    point_groups)``, with the FFT path's kernel spectrum read from, or written to,
    ``"fft_spectra"``.

    It holds no parameters, so the parameter tree is that of a plain ``nn.Conv``."""

    matmul_dtype: str = "float32"
    point_groups: int = 1

    @nn.compact
    def __call__(self, lhs, rhs, window_strides, padding, lhs_dilation=None,
                 rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                 batch_group_count=1, precision=None, preferred_element_type=None):
        args = (lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                dimension_numbers, feature_group_count, batch_group_count)
        pads = conv3d_ops.fft_pads(*args, preferred_element_type=preferred_element_type,
                                   matmul_dtype=self.matmul_dtype)
        cached = self.has_variable(FFT_SPECTRA, "spectrum")
        storing = self.is_mutable_collection(FFT_SPECTRA) and not self.is_initializing()
        if pads is None or not (cached or storing):
            return conv3d_ops.conv_general_dilated_in(self.matmul_dtype, self.point_groups)(
                *args, precision, preferred_element_type)
        if cached:
            spectrum = self.get_variable(FFT_SPECTRA, "spectrum")
        else:
            spectrum = fft_conv.kernel_spectrum(lhs.shape, rhs, pads)
            self.put_variable(FFT_SPECTRA, "spectrum", spectrum)
        return fft_conv.conv3d_fft(lhs, rhs, pads, spectrum=spectrum)


@functools.cache
def conv_cls(matmul_dtype: str, point_groups: int = 1):
    """``SpectrumCachingConv`` bound to ``matmul_dtype`` and ``point_groups`` (one object
    per pair, so equal ``nn.Conv`` modules compare equal)."""
    return functools.partial(SpectrumCachingConv, matmul_dtype=matmul_dtype,
                             point_groups=point_groups)


def with_fft_spectra(model: nn.Module, variables, *args, **kwargs):
    """``variables`` plus the ``"fft_spectra"`` of ``model``'s FFT convolutions for
    inputs shaped as ``args`` (``model.apply(variables, *args, **kwargs)``; array keyword
    arguments are traced, the others static and hashable). Without FFT convolutions
    (another backend, small volumes) the variables come back unchanged.

    Only the spectra are computed: the rest of the model is traced but dead code to XLA.
    The jitted function is kept per model and static arguments, so new weights of the
    same model cost one run of the spectra (~0.1 s for the CPN), not a new trace.
    """
    dynamic = {k: v for k, v in kwargs.items() if isinstance(v, (jax.Array, np.ndarray))}
    static = tuple(sorted((k, v) for k, v in kwargs.items() if k not in dynamic))
    variables = {k: v for k, v in variables.items() if k != FFT_SPECTRA}
    out = _spectra_fn(model, static)(variables, args, dynamic)
    return {**variables, FFT_SPECTRA: out} if out else variables


@functools.lru_cache(maxsize=16)
def _spectra_fn(model: nn.Module, static: tuple):
    def spectra(variables, args, dynamic):
        _, mutated = model.apply(variables, *args, mutable=[FFT_SPECTRA], **dict(static),
                                 **dynamic)
        return mutated.get(FFT_SPECTRA, {})

    return jax.jit(spectra)
