"""Stride-1 3D convolution through the FFT, for large kernels (V2V's 7x7x7 front conv).

Why: a direct k^3 conv costs k^3 multiply-adds per output voxel and channel pair (343
for V2V's k7); in the frequency domain it is one complex multiply-add per frequency and
channel pair, plus the transforms. On the 2-core AMD EPYC the CPN's 17 -> 16 k7 conv at
80x80x20 took 557 ms forward as an unfolded 2D conv (``vtp_jax.ops.conv3d``), 2.4 s
forward + backward; timings of this path in benchmarks/RESULTS.md "session 7".

Correlation (the convolution of deep learning, no kernel flip) with explicit padding:
``y[n] = sum_t w[t] x[n + t - lo]`` for n < X' = X + lo + hi - k + 1, zero outside x.
With x zero-padded to a length N >= X + max(lo, hi) per axis, the circular correlation
equals y on its first X' entries (no index wraps onto the data), and in the frequency
domain it is ``Y[f] = X[f] K[f]`` with ``K[f] = sum_t w[t] exp(+2 pi i f (t - lo) / N)``.
X comes from ``jnp.fft.rfftn`` (real input: z keeps N_z / 2 + 1 frequencies); K, of a
kernel with only k taps per axis, from three small DFT matrix products (cheaper than an
FFT of the zero-padded kernel, C * O of them), written as real products. The
channel sum is an elementwise multiply and reduce over C (a batched complex matmul of
[1, C] x [C, O] per frequency ran 7x slower). Gradients are autodiff's (FFTs and
products transpose to FFTs and products). Round-off: ~5e-7 of the largest output in
float32. The kernel spectrum depends on the weights and the input's extent only, so
inference may compute it once (``kernel_spectrum``) and pass it in: ~100 ms of the CPN's
~650 ms forward (2-core AMD EPYC, session 12; ``vtp_jax.models.kernel_cache``). With a
cached spectrum the FFTs and channel sums run in groups of channels, for a second CPU
core (``_grouped_fft``).
"""

import functools
import operator

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from vtp_jax.ops import cpu_groups


# Prime factors an FFT length may have. 7 too: its radix is fast, and the CPN grid's 83
# (80 + 3) then rounds to 84 instead of 90, 13 % fewer frequencies per 2D slice: the k7
# 17 -> 16 conv at 80x80x20 173 -> 153 ms forward, 403 -> 328 ms gradient; 15 -> 16 at
# 64^3 (67 -> 70, not 72) 353 -> 331 / 865 -> 801 ms (2-core Intel Xeon, one process,
# alternating; benchmarks/RESULTS.md, session 11).
FFT_PRIMES = (2, 3, 5, 7)


def fft_length(n: int) -> int:
    """The smallest length >= n with no prime factor outside ``FFT_PRIMES``."""
    m = n
    while True:
        r = m
        for p in FFT_PRIMES:
            while r % p == 0:
                r //= p
        if r == 1:
            return m
        m += 1


def fft_lengths(spatial, pads) -> tuple[int, int, int]:
    """FFT lengths (Nx, Ny, Nz) for a volume of extent ``spatial`` under ``pads``."""
    return tuple(fft_length(n + max(lo, hi)) for n, (lo, hi) in zip(spatial, pads))


def spectrum_bytes(lhs_shape, rhs_shape, pads) -> int:
    """Bytes of the kernel spectrum [C, O, Nx, Ny, Nz // 2 + 1] (complex64) that
    ``conv3d_fft`` builds for these shapes."""
    nx, ny, nz = fft_lengths(lhs_shape[1:4], pads)
    return 8 * rhs_shape[3] * rhs_shape[4] * nx * ny * (nz // 2 + 1)


def _dft(taps: int, lo: int, n: int, half: bool) -> np.ndarray:
    """[F, taps] with F = n (or n // 2 + 1 if ``half``): exp(+2 pi i f (t - lo) / n)."""
    f = np.arange(n // 2 + 1 if half else n)[:, None]
    t = np.arange(taps)[None, :] - lo
    return np.exp(2j * np.pi * f * t / n)


def _dft_along(d: np.ndarray, re, im, axis: int):
    """(D_r + i D_i) (re + i im) contracted along ``axis`` of [..., k, ...] -> [..., F,
    ...] as real products of the stacked parts (``im`` None: a real input); returns
    (real, imag)."""
    dr, di = d.real, d.imag
    if im is None:
        parts, matrix = re[None], np.stack([dr, di])[:, None]  # [1, ...], [2, 1, F, k]
    else:
        parts = jnp.stack([re, im])  # [2, ...]
        matrix = np.array([[dr, -di], [di, dr]])  # [2 (out re/im), 2 (in re/im), F, k]
    out = jnp.tensordot(jnp.asarray(matrix, re.dtype), parts, axes=((1, 3), (0, axis + 1)))
    return jnp.moveaxis(out[0], 0, axis), jnp.moveaxis(out[1], 0, axis)


def _kernel_spectrum(rhs, pads, lengths):
    """K [C, O, Nx, Ny, Nz // 2 + 1] complex of a [kx, ky, kz, C, O] kernel, in the
    channels-first layout of ``jnp.fft.rfftn`` over the trailing axes."""
    w = rhs.transpose(3, 4, 0, 1, 2)  # [C, O, kx, ky, kz]
    (lx, _), (ly, _), (lz, _) = pads
    nx, ny, nz = lengths
    # z first (the half spectrum), then y, then x: the big result comes last.
    re, im = _dft_along(_dft(w.shape[4], lz, nz, True), w, None, 4)
    re, im = _dft_along(_dft(w.shape[3], ly, ny, False), re, im, 3)
    re, im = _dft_along(_dft(w.shape[2], lx, nx, False), re, im, 2)
    return lax.complex(re, im)


def spectrum_shape(lhs_shape, rhs_shape, pads) -> tuple[int, ...]:
    """Shape [C, O, Nx, Ny, Nz // 2 + 1] of ``kernel_spectrum`` for these shapes."""
    nx, ny, nz = fft_lengths(lhs_shape[1:4], pads)
    return (rhs_shape[3], rhs_shape[4], nx, ny, nz // 2 + 1)


def kernel_spectrum(lhs_shape, rhs, pads):
    """The kernel spectrum K [C, O, Nx, Ny, Nz // 2 + 1] (complex) that ``conv3d_fft``
    multiplies with the input's, for an input of shape ``lhs_shape`` [B, X, Y, Z, C].

    It depends on the kernel and the input's extent only, so inference over many inputs
    can compute it once and pass it to ``conv3d_fft`` (``vtp_jax.models.kernel_cache``)."""
    return _kernel_spectrum(rhs, pads, fft_lengths(lhs_shape[1:4], pads))


def conv3d_fft(lhs, rhs, pads, spectrum=None):
    """The stride-1 3D correlation of ``lhs`` with ``rhs`` under explicit ``pads``, by FFT.

    Note: B batch, X Y Z spatial, C input and O output channels.

    Args:
      lhs: [B, X, Y, Z, C] float32 (or float64).
      rhs: [kx, ky, kz, C, O] (DHWIO, as ``flax.linen.Conv``).
      pads: ((lo, hi),) per spatial axis, each >= 0.
      spectrum: None, or ``kernel_spectrum(lhs.shape, rhs, pads)`` computed earlier. It
        is used in place of ``rhs``'s in the forward pass; derivatives are those of the
        convolution with ``rhs`` (bilinear: the kernel's tangent is transformed on the
        fly), so gradients stay exact as long as the spectrum is that of ``rhs``.

    Returns:
      [B, X', Y', Z', O], X' = X + lo + hi - kx + 1 (and so on): ``lax.conv_general_dilated``
      with those pads, NDHWC / DHWIO, up to round-off.
    """
    if spectrum is None:
        return _conv3d_fft(lhs, rhs, pads, None)
    expected = spectrum_shape(lhs.shape, rhs.shape, pads)
    if tuple(spectrum.shape) != expected:
        raise ValueError(f"conv3d_fft (vtp_jax/ops/fft_conv.py): spectrum must be {expected} "
                         f"for lhs {lhs.shape} and rhs {rhs.shape} under pads {pads}, got "
                         f"{tuple(spectrum.shape)}: it was computed for other shapes")
    return _cached_fft(lhs, rhs, spectrum, tuple(map(tuple, pads)))


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _cached_fft(lhs, rhs, spectrum, pads):
    return _grouped_fft(lhs, rhs, pads, spectrum, input_groups=INPUT_GROUPS,
                        output_groups=OUTPUT_GROUPS)


@_cached_fft.defjvp
def _cached_fft_jvp(pads, primals, tangents):
    lhs, rhs, spectrum = primals
    d_lhs, d_rhs, _ = tangents  # the spectrum is derived data: no derivative of its own
    out = _cached_fft(lhs, rhs, spectrum, pads)
    # The tangents take the ungrouped form: transposed, each group's slice of the
    # spectrum would become a zero-padded copy of the whole (29 GB for the CPN's k7).
    # Bilinear in (lhs, rhs): d(lhs * rhs) = d_lhs * rhs + lhs * d_rhs.
    d_out = (_conv3d_fft(d_lhs, rhs, pads, spectrum) + _conv3d_fft(lhs, d_rhs, pads, None))
    return out, d_out


# Groups of input and of output channels whose FFTs and channel sums run apart when a
# cached spectrum is given (inference; ``_grouped_fft``), at most.
INPUT_GROUPS = 9
OUTPUT_GROUPS = 16


def _conv3d_fft(lhs, rhs, pads, spectrum):
    return _grouped_fft(lhs, rhs, pads, spectrum, input_groups=1, output_groups=1)


def _grouped_fft(lhs, rhs, pads, spectrum, *, input_groups: int, output_groups: int):
    """The correlation with the input's FFTs in ``input_groups`` groups of channels and
    the channel sum and inverse FFT in ``output_groups`` groups of output channels
    (at most C and O; the cached path passes ``INPUT_GROUPS``, ``OUTPUT_GROUPS``).

    Why: XLA's CPU runtime runs one FFT or one fused multiply-reduce on one thread, and
    independent ones on both cores only when more than 8 are ready at once
    (``vtp_jax.ops.cpu_groups``). As one op each, the CPN's k7 17 -> 16 conv ran 55 of
    its ~60 ms with the second core idle (2-core AMD EPYC Zen 4); in 9 x 16 groups the
    CPN forward ran 1.04x faster (benchmarks/RESULTS.md, session 18).
    """
    b, *spatial, c = lhs.shape
    o, ks = rhs.shape[-1], rhs.shape[:3]
    lengths = fft_lengths(spatial, pads)
    out_extent = tuple(n + lo + hi - k + 1 for n, (lo, hi), k in zip(spatial, pads, ks))
    # Channels first: the FFTs run over the trailing axes.
    padded = jnp.pad(lhs.transpose(0, 4, 1, 2, 3),
                     ((0, 0), (0, 0), *((0, m - n) for m, n in zip(lengths, spatial))))
    inputs = cpu_groups.group_ranges(c, input_groups)
    x_hats = [jnp.fft.rfftn(padded[:, a:e], axes=(2, 3, 4)) for a, e in inputs]
    if spectrum is None:
        spectrum = _kernel_spectrum(rhs, pads, lengths)
    kernel = spectrum.astype(x_hats[0].dtype)  # [C, O, Nx, Ny, Fz]
    ys = []
    for oa, oe in cpu_groups.group_ranges(o, output_groups):
        # The channel sum as multiply-adds of whole spectra (one fused pass per group; a
        # batched [1, C] x [C, O] matmul per frequency ran several times slower).
        y_hat = functools.reduce(operator.add, (
            jnp.sum(x_hat[:, :, None] * kernel[None, a:e, oa:oe], axis=1)
            for (a, e), x_hat in zip(inputs, x_hats)))  # [B, O', Nx, Ny, Fz]
        y = jnp.fft.irfftn(y_hat, s=lengths, axes=(2, 3, 4)).astype(lhs.dtype)
        ys.append(y[:, :, :out_extent[0], :out_extent[1], :out_extent[2]])
    return jnp.concatenate(ys, axis=1).transpose(0, 2, 3, 4, 1)
