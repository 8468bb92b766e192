"""Sinkhorn sorting of buckets: log-domain Sinkhorn normalisation, Gumbel-Sinkhorn,
the bucket sort scores (AttentionSortNet / SimpleSortNet) and the differentiable top-k.

Everything follows ``lucidrains/sinkhorn-transformer`` 0.11.4 as used by VTP
(PROTOCOLS.md sections 2.2 and 3.4-3.6). Pure jax.numpy; the attention that uses the
sorting matrices lives in ``vtp_jax.ops.attention``.

Axis letters: H heads, N query buckets, M key buckets, T tokens per bucket, D head dim.
"""

import jax
import jax.numpy as jnp


# The library's epsilon in ``log(t + eps)`` and in the Gumbel sampler.
LOG_EPS = 1e-6


def _compute_dtype(dtype) -> jnp.dtype:
    """float64 stays float64; everything else (bf16, f16, f32) is normalised in float32."""
    return jnp.float64 if jnp.dtype(dtype) == jnp.float64 else jnp.float32


def _safe_normalise(s: jax.Array, axis: int) -> jax.Array:
    """``s - logsumexp(s, axis)``, leaving slices that are entirely -inf at -inf.

    The double ``where`` keeps both the value and the gradient NaN-free for dead slices.
    """
    alive = jnp.any(s > -jnp.inf, axis=axis, keepdims=True)
    lse = jax.nn.logsumexp(jnp.where(alive, s, 0.0), axis=axis, keepdims=True)
    return s - jnp.where(alive, lse, 0.0)


def log_sinkhorn(log_alpha: jax.Array, num_iters: int) -> jax.Array:
    """Log-domain Sinkhorn normalisation (rows first, then columns, per iteration).

    Each iteration does ``S -= logsumexp(S, -1)`` (rows of ``exp(S)`` sum to one) and then
    ``S -= logsumexp(S, -2)`` (columns sum to one), exactly like the library's
    ``sinkhorn_sorting_operator``. After the last step the columns are exact and the rows
    approximate; ``exp`` of the result approaches a doubly stochastic matrix.

    Edge cases: finite inputs of any magnitude give finite outputs (logsumexp subtracts
    the maximum). ``-inf`` entries stay ``-inf`` (probability 0). A row or column that is
    entirely ``-inf`` is left at ``-inf`` (that row/column of ``exp`` is all zeros, no
    NaN, zero gradient); if the finite pattern has no total support the marginals simply
    do not converge to one.

    Args:
      log_alpha: [..., N, M] log scores (float32 or float64; lower precisions are
        computed in float32 and cast back).
      num_iters: number of row+column iterations (static, >= 0).

    Returns:
      [..., N, M] log of the normalised matrix, same dtype as ``log_alpha``.

    References:
      VTP paper, Sinkhorn equations S^k = F_c(F_r(S^{k-1})); PROTOCOLS.md 3.5.
    """
    if log_alpha.ndim < 2:
        raise ValueError(
            f"log_sinkhorn: log_alpha must be [..., N, M], got shape {log_alpha.shape}"
        )
    if num_iters < 0:
        raise ValueError(f"log_sinkhorn: num_iters must be >= 0, got {num_iters}")
    def step(s, _):
        s = _safe_normalise(s, axis=-1)
        return _safe_normalise(s, axis=-2), None

    # A scan, not a Python loop: XLA's compile time explodes on long unrolled chains of
    # dependent reductions (20 unrolled iterations took ~20 s to compile on CPU).
    s = log_alpha.astype(_compute_dtype(log_alpha.dtype))
    s, _ = jax.lax.scan(step, s, length=num_iters)
    return s.astype(log_alpha.dtype)


def sample_gumbel(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
    """The library's Gumbel noise ``G = -log(-log(U + 1e-6) + 1e-6)``, U ~ Uniform[0, 1).

    ``U`` is exactly ``jax.random.uniform(key, shape, dtype)``, so tests can redraw it.
    """
    u = jax.random.uniform(key, shape, dtype)
    return -jnp.log(-jnp.log(u + LOG_EPS) + LOG_EPS)


def gumbel_sinkhorn(
    key: jax.Array | None,
    log_alpha: jax.Array,
    *,
    num_iters: int,
    temperature: float,
    noise: bool = True,
) -> jax.Array:
    """Gumbel-Sinkhorn soft permutation ``P = exp(log_sinkhorn((log_alpha + G) / tau))``.

    Args:
      key: typed PRNG key for the noise; required when ``noise`` is True, ignored
        otherwise. The uniform draw is ``jax.random.uniform(key, log_alpha.shape)``.
      log_alpha: [..., N, M] log scores (for VTP ``log(ReLU(R) + 1e-6)``).
      num_iters: Sinkhorn iterations (VTP: 5).
      temperature: tau > 0 (VTP: 0.75).
      noise: False sets G = 0 (deterministic evaluation mode).

    Returns:
      [..., N, M] approximately doubly stochastic matrix (columns exact), float32
      (float64 for float64 input).

    References:
      PROTOCOLS.md 3.5 (``gumbel_sinkhorn`` / ``sample_gumbel`` in the library).
    """
    if temperature <= 0:
        raise ValueError(f"gumbel_sinkhorn: temperature must be > 0, got {temperature}")
    s = log_alpha.astype(_compute_dtype(log_alpha.dtype))
    if noise:
        if key is None:
            raise ValueError(
                "gumbel_sinkhorn: noise=True needs an explicit PRNG `key` (there is no "
                "global RNG); pass key=jax.random.key(...) or noise=False"
            )
        s = s + sample_gumbel(key, s.shape, s.dtype)
    return jnp.exp(log_sinkhorn(s / temperature, num_iters))


def _bucket(t: jax.Array, num_buckets: int) -> jax.Array:
    """[H, L, D] -> [H, N, L/N, D]."""
    h, length, d = t.shape
    return t.reshape(h, num_buckets, length // num_buckets, d)


def attention_sort_scores(q_buckets: jax.Array, k_buckets: jax.Array) -> jax.Array:
    """AttentionSortNet log scores ``log(ReLU(mean(Q_i) . mean(K_j) / sqrt(D)) + 1e-6)``.

    Args:
      q_buckets: [H, N, T, D] bucketed queries (N = 1 for the n_sortcut pooling).
      k_buckets: [H, M, T', D] bucketed keys.

    Returns:
      [H, N, M] log scores, ready for ``gumbel_sinkhorn`` (float32/float64).

    References:
      PROTOCOLS.md 3.4 (AttentionSortNet, no parameters) and 3.5 step 1.
    """
    return jnp.log(jax.nn.relu(attention_sort_logits(q_buckets, k_buckets)) + LOG_EPS)


def attention_sort_logits(q_buckets: jax.Array, k_buckets: jax.Array) -> jax.Array:
    """The raw AttentionSortNet matrix ``R = mean(Q_i) . mean(K_j) / sqrt(D)``, [H, N, M].

    The top-k path (``non_permutative``) uses R itself, without ReLU or log.
    """
    dtype = _compute_dtype(q_buckets.dtype)
    sq = jnp.mean(q_buckets.astype(dtype), axis=2)  # [H, N, D]
    sk = jnp.mean(k_buckets.astype(dtype), axis=2)  # [H, M, D]
    scale = q_buckets.shape[-1] ** -0.5
    return jnp.einsum("hnd,hmd->hnm", sq, sk) * scale  # [H, N, M]


def simple_sort_scores(
    q_buckets: jax.Array, k_buckets: jax.Array, weight: jax.Array
) -> jax.Array:
    """SimpleSortNet matrix ``R = ReLU([sum(Q_i); sum(K_i)] @ W)`` (learned, not logged).

    Args:
      q_buckets: [H, N, T, D] bucketed queries.
      k_buckets: [H, N, T, D] bucketed keys (same bucketing as the queries).
      weight: [H, 2D, M] learned projection (the library initialises it N(0, 1) and
        needs M = number of key buckets, i.e. a fixed sequence length).

    Returns:
      [H, N, M] non-negative scores R. For Gumbel-Sinkhorn pass ``log(R + 1e-6)``
      (see ``simple_sort_log_scores``); the top-k path uses R directly.

    References:
      PROTOCOLS.md 3.4 (SimpleSortNet).
    """
    h, n, _, d = q_buckets.shape
    if weight.shape[:2] != (h, 2 * d):
        raise ValueError(
            f"simple_sort_scores: weight must be [H={h}, 2D={2 * d}, M], got {weight.shape}"
        )
    dtype = _compute_dtype(q_buckets.dtype)
    x = jnp.concatenate(
        [jnp.sum(q_buckets.astype(dtype), axis=2), jnp.sum(k_buckets.astype(dtype), axis=2)],
        axis=-1,
    )  # [H, N, 2D]
    return jax.nn.relu(jnp.einsum("hnc,hcm->hnm", x, weight.astype(dtype)))  # [H, N, M]


def simple_sort_log_scores(
    q_buckets: jax.Array, k_buckets: jax.Array, weight: jax.Array
) -> jax.Array:
    """``log(simple_sort_scores(...) + 1e-6)``, [H, N, M], the Gumbel-Sinkhorn input."""
    return jnp.log(simple_sort_scores(q_buckets, k_buckets, weight) + LOG_EPS)


def differentiable_topk(x: jax.Array, k: int, temperature: float = 1.0) -> jax.Array:
    """The library's iterative differentiable top-k over the last axis.

    k times: ``s = softmax(x / tau)``; keep ``s`` at its argmax only (zeros elsewhere);
    set that entry of ``x`` to -inf. The gradient flows through the kept softmax
    weights. Output rows are ordered query-major: row ``i * k + j`` is the j-th pick of
    input row i (the library's ``cat(dim=-1).reshape``).

    Args:
      x: [..., N, M] scores.
      k: number of picks, 1 <= k <= M.
      temperature: softmax temperature.

    Returns:
      [..., k * N, M] sparse selection weights.

    References:
      PROTOCOLS.md 3.6 (``differentiable_topk``).
    """
    *lead, n, m = x.shape
    if not 1 <= k <= m:
        raise ValueError(f"differentiable_topk: need 1 <= k <= M={m}, got k={k}")
    picks = []
    for _ in range(k):
        s = jax.nn.softmax(x / temperature, axis=-1)
        chosen = jax.nn.one_hot(jnp.argmax(s, axis=-1), m, dtype=bool)  # [..., N, M]
        picks.append(jnp.where(chosen, s, 0.0))
        x = jnp.where(chosen, -jnp.inf, x)
    return jnp.stack(picks, axis=-2).reshape(*lead, k * n, m)  # [..., N*k, M]


def hard_from_soft(p: jax.Array) -> jax.Array:
    """Straight-through hard permutation: row-wise argmax one-hot forward, soft gradient.

    The row-wise argmax of a Sinkhorn matrix is a permutation whenever P is close to
    one (low temperature, enough iterations); otherwise two rows may pick the same
    bucket. A true assignment (``scipy.optimize.linear_sum_assignment``) is not
    jittable and is only used as a host-side reference in the tests.

    Args:
      p: [..., N, M] soft permutation.

    Returns:
      [..., N, M] one-hot rows (value), with the gradient of ``p`` (straight-through).
    """
    hard = jax.nn.one_hot(jnp.argmax(p, axis=-1), p.shape[-1], dtype=p.dtype)
    return p + jax.lax.stop_gradient(hard - p)
