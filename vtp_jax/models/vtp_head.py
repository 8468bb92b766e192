"""The VTP second-stage head (released code and paper readings) and its presets.

References: VTP ``volumetric_transformer_pose.py`` (PROTOCOLS.md 2.1-2.4, 2.6) and the
paper's method section (vtp_paper.tex, "3D Conv and Residual block", "Sinkhorn Sparse
Transformer on voxel grids").

As released (``VTPHead()`` defaults, preset "released"): two parallel branches on the
same input cube X [P, X, Y, Z, J]:
  * transformer: 1x1x1 embedding (Dense J -> E with bias), flatten to L = X*Y*Z tokens
    (x slowest, z fastest), + learned position embedding [L, E] (zero init), dropout
    0.1, ``SinkhornTransformer(depth, E, heads)``, reshape back to [P, X, Y, Z, E];
  * conv: Conv3d k3 J -> C1 + BN + ReLU -> Conv3d k3 C1 -> C2 + BN + ReLU;
then concat [conv | transformer] (C2 + E) -> Conv3d k3 -> J + BN + ReLU -> Conv3d k3
J -> J + BN + ReLU. The output is non-negative and goes to the soft-argmax (beta 100).

Paper readings (PROTOCOLS 2.4), each a constructor switch:
  * ``convs_before_embedding``: "the aggregated 3D features are passed through 3D
    convolutions before being flattened into sequential embeddings" - the conv branch
    output is embedded and fed to the transformer, and its features are concatenated
    again with the transformer output ("again concatenated ... by a residual design");
  * ``paper_residual_block``: the conv branch is the method section's residual block of
    three convolutions: conv3 (J -> C2) + BN + ReLU, conv3 (C2 -> C2) + BN, plus a
    conv1 (J -> C2) + BN shortcut, summed and ReLU'd (BN as in the commented-out text
    "all 3D convolutional blocks adopt CNN + BN + ReLU"); C1 is then unused.
Note the paper writes the flattening as s_{x + h y + h w z} (x fastest); we follow the
code (x slowest, z fastest), which is what the bucket geometry of PROTOCOLS 2.4 assumes.

Init: PyTorch defaults as in the released code (kaiming_uniform(a=sqrt(5)) ==
variance_scaling(1/3, "fan_in", "uniform") weights, U(+-1/sqrt(fan_in)) biases) for the
convs and the embedding; BN scale 1, bias 0; position embedding 0. The transformer's
own init is that of ``vtp_jax.models.attention.SinkhornTransformer``.

The transformer runs per proposal: ``SinkhornTransformer`` vmaps the attention over the
P axis with an independent Gumbel key per proposal, so proposals never attend to each
other; BatchNorm is the only cross-proposal coupling and it is masked.

RNG streams: "dropout" (train only) and "gumbel" (Sinkhorn noise; in train, and in eval
only with ``stochastic_eval=True``, which is what the released library does).
"""

import math
from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from vtp_jax.models.attention import SinkhornTransformer
from vtp_jax.models.kernel_cache import KERNEL_CACHE
from vtp_jax.models.layers import Conv3DBlock, Res3DBlock, torch_bias_init, torch_kernel_init
from vtp_jax.ops.mixed_matmul import MATMUL_DTYPES, dense_dot_general


BRANCHES = ("both", "conv", "transformer")
# Attention names whose functions take a ``bucket_size`` option.
_BUCKETED = ("sinkhorn", "local")


class VTPHead(nn.Module):
    """VTP pose head for a batch of P proposal cubes.

    Attributes:
      num_joints: J.
      cube_shape: (X, Y, Z) of the proposal cubes (30^3 released, 32^3 paper).
      embed_dim: E, transformer width.
      heads: attention heads.
      depth: transformer layers.
      bucket_size: tokens per Sinkhorn bucket (120 released, 128 paper); ignored by the
        dense attentions and by a user callable.
      conv_widths: (C1, C2) of the conv branch.
      dropout_rate: dropout on the embedded tokens.
      branches: "both" | "conv" | "transformer" (single-branch ablations, paper Table).
      convs_before_embedding: paper reading, see the module docstring.
      paper_residual_block: paper reading, see the module docstring.
      attention: name for ``get_attention_fn`` or a callable ``fn(q, k, v, *, key=None,
        deterministic=False)``.
      attention_options: extra options of the attention function (e.g. num_iters,
        temperature, value_fix); ``bucket_size`` is added for bucketed attentions.
      stochastic_eval: also draw Gumbel noise in eval (released-library behaviour).
      remat: rematerialise the transformer blocks (memory for compute). At VTP's
        depths it only costs: cpu-small's train step ran 0.88x, paper's 0.92x, with
        XLA's peak unchanged (benchmarks/RESULTS.md, session 22).
      output_scale_init: initial BN scale of the last decoder block. 1.0 is the released
        code's (PyTorch default): the output is then batch-normalised to unit spread and
        the beta = 100 soft-argmax starts as a near-argmax at a random voxel, with tiny,
        noisy gradients. A small value (e.g. 0.01) starts it smooth, near the cube
        centre (the V2V PRN gets this from its N(0, 0.001) weights). Only the initial
        value changes; the parameters are the same.
      matmul_dtype: "float32" (the released code's precision) or "bfloat16": the
        embedding's and the transformer's Dense products take bfloat16 operands with
        float32 accumulation, forward and backward (``vtp_jax.ops.mixed_matmul``; ~4x
        the float32 rate on CPUs with AMX), and so do the convolutions with at least
        ``vtp_jax.ops.conv3d.MATMUL_MIN_CHANNELS`` input and output channels (the
        128 -> 256 conv of the released branch). The other convolutions, the attention
        op, BatchNorm and the soft-argmax stay float32; parameters are float32 either way.
        The project's CPU configs (``configs/common.apply_cpu_scale``) train with
        "bfloat16", at no accuracy cost there (RESULTS.md "Mixed precision").
      bn_axis_name: forwarded to the masked BatchNorms.
      eval_chunk: proposals per step of the eval forward (``train=False``; None: all at
        once). There BatchNorm uses its running statistics, so proposals are independent
        and a ``scan`` over chunks of them gives the same volumes; one at a time ran
        faster on the 2-core CPU than all ten at once (released 7.9 -> 5.6 s, cpu-small
        256 -> 210 ms: a tenth of the activations stays in cache, benchmarks/RESULTS.md,
        session 11). Chunks without a valid proposal are skipped (``lax.cond``; under
        ``vmap`` both branches run). Training always runs the batch at once (BN
        statistics over it). To inspect activations at eval
        (``apply(..., capture_intermediates=True)``) use ``eval_chunk=None``: flax's
        scan cannot carry them out.
    """

    num_joints: int
    cube_shape: tuple[int, int, int] = (30, 30, 30)
    embed_dim: int = 256
    heads: int = 4
    depth: int = 1
    bucket_size: int = 120
    conv_widths: tuple[int, int] = (128, 256)
    dropout_rate: float = 0.1
    branches: str = "both"
    convs_before_embedding: bool = False
    paper_residual_block: bool = False
    attention: str | Callable = "sinkhorn"
    attention_options: Mapping[str, Any] | None = None
    stochastic_eval: bool = False
    remat: bool = False
    output_scale_init: float = 1.0
    matmul_dtype: str = "float32"
    bn_axis_name: str | None = None
    eval_chunk: int | None = 1

    def _attention_options(self, train: bool) -> dict[str, Any]:
        options = dict(self.attention_options or {})
        if isinstance(self.attention, str) and self.attention in _BUCKETED:
            options.setdefault("bucket_size", self.bucket_size)
        if self.attention == "sinkhorn":
            # Only a training call is differentiated: the CPU groups of query buckets
            # pay off in the backward (vtp_jax.ops.attention.QUERY_GROUPS).
            options.setdefault("query_groups", "train" if train else "eval")
        return options

    def _conv_branch(self, x, valid, train):
        kw = dict(weight_init="torch", bn_axis_name=self.bn_axis_name,
                  matmul_dtype=self.matmul_dtype)
        c1, c2 = self.conv_widths
        if self.paper_residual_block:
            return Res3DBlock(c2, **kw)(x, valid, train=train)
        x = Conv3DBlock(c1, 3, **kw)(x, valid, train=train)
        return Conv3DBlock(c2, 3, **kw)(x, valid, train=train)

    def _transformer_branch(self, x, train):
        p = x.shape[0]
        length = math.prod(self.cube_shape)
        rows = x.reshape(-1, x.shape[-1])  # [P*L, J]
        rows = nn.Dense(self.embed_dim, kernel_init=torch_kernel_init(),
                        bias_init=torch_bias_init(x.shape[-1]), name="embedding",
                        dot_general=dense_dot_general(self.matmul_dtype))(rows)
        tokens = rows.reshape(p, length, self.embed_dim)  # [P, L, E], x slowest, z fastest
        pos = self.param("position_embedding", nn.initializers.zeros,
                         (length, self.embed_dim), jnp.float32)
        tokens = tokens + pos[None]  # [P, L, E]
        tokens = nn.Dropout(self.dropout_rate)(tokens, deterministic=not train)
        tokens = SinkhornTransformer(
            depth=self.depth, dim=self.embed_dim, heads=self.heads, attention=self.attention,
            attention_options=self._attention_options(train), remat=self.remat,
            matmul_dtype=self.matmul_dtype, name="transformer")(
                tokens, deterministic=not (train or self.stochastic_eval))
        return tokens.reshape(p, *self.cube_shape, self.embed_dim)  # [P, X, Y, Z, E]

    def __call__(self, cubes: jax.Array, valid: jax.Array, *, train: bool) -> jax.Array:
        """Joint volumes for each proposal.

        Note: P = proposals, X Y Z = ``cube_shape``, J = joints.

        Args:
          cubes: [P, X, Y, Z, J] projected heatmap cubes (values in [0, 1]).
          valid: [P] bool; invalid proposals are excluded from BN statistics and their
            outputs are zero.
          train: training mode (batch statistics, dropout, Gumbel noise).

        Returns:
          [P, X, Y, Z, J] non-negative joint volumes.
        """
        expected = (*self.cube_shape, self.num_joints)
        if cubes.ndim != 5 or tuple(cubes.shape[1:]) != expected:
            raise ValueError(f"VTPHead (vtp_jax/models/vtp_head.py): cubes must be "
                             f"[P, {', '.join(map(str, expected))}], got {cubes.shape}")
        if valid.shape != cubes.shape[:1]:
            raise ValueError(f"VTPHead (vtp_jax/models/vtp_head.py): valid must be "
                             f"[{cubes.shape[0]}], got {valid.shape}")
        if self.branches not in BRANCHES:
            raise ValueError(f"VTPHead (vtp_jax/models/vtp_head.py): branches must be one of "
                             f"{BRANCHES}, got {self.branches!r}")
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(f"VTPHead (vtp_jax/models/vtp_head.py): matmul_dtype must be one "
                             f"of {MATMUL_DTYPES}, got {self.matmul_dtype!r}")
        if self.eval_chunk is not None and self.eval_chunk < 1:
            raise ValueError(f"VTPHead (vtp_jax/models/vtp_head.py): eval_chunk must be None "
                             f"or >= 1, got {self.eval_chunk!r}")
        p, chunk = cubes.shape[0], self.eval_chunk
        # init creates the variables the scan broadcasts, and so does a call that stores
        # the convs' cached kernels (``kernel_cache``): both run the batch at once.
        if (train or chunk is None or p <= chunk or self.is_initializing()
                or self.is_mutable_collection(KERNEL_CACHE)):
            return self._volumes(cubes, valid, train)
        steps = -(-p // chunk)
        pad = steps * chunk - p  # padded proposals are invalid: zero cubes, zero volumes
        cubes = jnp.pad(cubes, ((0, pad),) + ((0, 0),) * 4)
        valid = jnp.pad(valid, (0, pad))
        scan = nn.scan(VTPHead._eval_step, variable_broadcast=True,
                       split_rngs={"gumbel": True}, length=steps)
        _, out = scan(self, None, (cubes.reshape(steps, chunk, *cubes.shape[1:]),
                                   valid.reshape(steps, chunk)))
        return out.reshape(steps * chunk, *out.shape[2:])[:p]

    def _eval_step(self, carry, chunk):
        # A chunk without a valid proposal is skipped: its volumes are zero anyway, and
        # the reference calls the head only for valid proposal slots at inference, so a
        # Shelf frame with 4 people costs 4 heads of the 10, not 10.
        cubes, valid = chunk
        return carry, nn.cond(jnp.any(valid), VTPHead._eval_volumes, VTPHead._eval_zeros,
                              self, cubes, valid)

    def _eval_volumes(self, cubes, valid):
        return self._volumes(cubes, valid, train=False)

    def _eval_zeros(self, cubes, valid):
        return jnp.zeros((*cubes.shape[:-1], self.num_joints), cubes.dtype)

    @nn.compact
    def _volumes(self, cubes: jax.Array, valid: jax.Array, train: bool) -> jax.Array:
        """The head on [P, X, Y, Z, J] cubes at once (see ``__call__``)."""
        features = []
        if self.branches != "transformer" or self.convs_before_embedding:
            conv = self._conv_branch(cubes, valid, train)  # [P, X, Y, Z, C2]
            if self.branches != "transformer":
                features.append(conv)
        if self.branches != "conv":
            source = conv if self.convs_before_embedding else cubes
            features.append(self._transformer_branch(source, train))  # [P, X, Y, Z, E]
        kw = dict(weight_init="torch", bn_axis_name=self.bn_axis_name,
                  matmul_dtype=self.matmul_dtype)
        # The conv of [conv | transformer] (C2 + E channels), which ConcatConv3d may
        # compute without concatenating them.
        x = Conv3DBlock(self.num_joints, 3, **kw)(features, valid, train=train)
        x = Conv3DBlock(self.num_joints, 3, bn_scale_init=self.output_scale_init, **kw)(
            x, valid, train=train)
        return jnp.where(valid[:, None, None, None, None], x, 0.0)


VTP_HEAD_PRESETS: dict[str, dict[str, Any]] = {
    # The official code and configs (vtp30_emb256.yaml, Shelf: 4 heads).
    "released": dict(cube_shape=(30, 30, 30), embed_dim=256, heads=4, depth=1,
                     bucket_size=120, conv_widths=(128, 256)),
    # The paper's text: 32^3 grid, bin 128, 2 heads, "3D Conv extract 256 channels",
    # convolutions (as the residual block) before the embedding.
    "paper": dict(cube_shape=(32, 32, 32), embed_dim=256, heads=2, depth=1, bucket_size=128,
                  conv_widths=(256, 256), convs_before_embedding=True,
                  paper_residual_block=True),
    "cpu-small": dict(cube_shape=(16, 16, 16), embed_dim=64, heads=2, depth=2, bucket_size=64,
                      conv_widths=(32, 64)),
    "cpu-tiny": dict(cube_shape=(8, 8, 8), embed_dim=32, heads=2, depth=1, bucket_size=32,
                     conv_widths=(16, 32)),
}


def vtp_head_preset(name: str, num_joints: int, **overrides) -> VTPHead:
    """A ``VTPHead`` from ``VTP_HEAD_PRESETS[name]`` with keyword overrides."""
    if name not in VTP_HEAD_PRESETS:
        raise ValueError(f"vtp_head_preset (vtp_jax/models/vtp_head.py): unknown preset "
                         f"{name!r}; expected one of {sorted(VTP_HEAD_PRESETS)}")
    return VTPHead(num_joints=num_joints, **{**VTP_HEAD_PRESETS[name], **overrides})
