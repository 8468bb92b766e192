"""Tests for vtp_jax.models.vtp_head (VTPHead, presets) incl. a small learning check."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.losses import pose_l1_loss
from vtp_jax.models.layers import count_params
from vtp_jax.models.vtp_head import vtp_head_preset
from vtp_jax.ops.attention import get_attention_fn
from vtp_jax.ops.soft_argmax import soft_argmax


pytestmark = pytest.mark.usefixtures("fast_compiles")


J = 3


def _abstract_params(head, cube_shape, joints, p=1):
    cubes = jnp.zeros((p, *cube_shape, joints))
    return jax.eval_shape(lambda k: head.init(k, cubes, jnp.ones(p, bool), train=False),
                          jax.random.key(0))["params"]


def test_released_param_count():
    params = _abstract_params(vtp_head_preset("released", 17), (30, 30, 30), 17)
    # PROTOCOLS 2.6: position embedding 6.912 M, conv branch 0.945 M, decoder 0.243 M,
    # embedding 4.6 k, Sinkhorn block 0.788 M; ~8.89 M in total.
    assert params["position_embedding"].shape == (27000, 256)
    assert count_params(params["embedding"]) == 17 * 256 + 256
    assert count_params(params["transformer"]) == pytest.approx(0.788e6, rel=2e-3)
    conv = count_params([params["Conv3DBlock_0"], params["Conv3DBlock_1"]])
    decoder = count_params([params["Conv3DBlock_2"], params["Conv3DBlock_3"]])
    assert conv == 17 * 27 * 128 + 128 + 128 * 27 * 256 + 256 + 2 * (128 + 256)
    assert decoder == 512 * 27 * 17 + 17 + 17 * 27 * 17 + 17 + 4 * 17
    assert count_params(params) == pytest.approx(8.89e6, rel=2e-3)


def test_paper_preset_structure():
    head = vtp_head_preset("paper", 17)
    params = _abstract_params(head, (32, 32, 32), 17)
    assert params["position_embedding"].shape == (32 ** 3, 256)
    # Residual block J -> 256 (conv3, conv3, conv1 shortcut) feeds the embedding 256 -> E.
    assert params["embedding"]["kernel"].shape == (256, 256)
    res = params["Res3DBlock_0"]
    assert {k: v["kernel"].shape for k, v in res.items() if "Conv" in k} == {
        "Conv_0": (3, 3, 3, 17, 256), "Conv_1": (3, 3, 3, 256, 256), "Conv_2": (1, 1, 1, 17, 256)}
    assert params["Conv3DBlock_0"]["Conv_0"]["kernel"].shape == (3, 3, 3, 512, 17)


@pytest.mark.parametrize("overrides", [
    dict(), dict(branches="conv"), dict(branches="transformer"),
    dict(convs_before_embedding=True), dict(paper_residual_block=True),
    dict(attention="local"), dict(attention="dense"), dict(remat=True),
    dict(attention=get_attention_fn("dense")),
])
def test_tiny_variants_shapes(overrides):
    head = vtp_head_preset("cpu-tiny", J, **overrides)
    cubes = jnp.zeros((2, 8, 8, 8, J))
    variables = jax.eval_shape(lambda k: head.init(k, cubes, jnp.ones(2, bool), train=False),
                               jax.random.key(0))
    out = jax.eval_shape(lambda v: head.apply(v, cubes, jnp.ones(2, bool), train=True,
                                              rngs={"dropout": jax.random.key(1),
                                                    "gumbel": jax.random.key(2)},
                                              mutable=["batch_stats"]), variables)
    assert out[0].shape == (2, 8, 8, 8, J)
    has_transformer = "transformer" in variables["params"]
    assert has_transformer == (overrides.get("branches") != "conv")


def test_bad_inputs():
    head = vtp_head_preset("cpu-tiny", J)
    with pytest.raises(ValueError, match="cubes must be"):
        head.init(jax.random.key(0), jnp.zeros((1, 8, 8, 4, J)), jnp.ones(1, bool), train=False)
    with pytest.raises(ValueError, match="branches"):
        vtp_head_preset("cpu-tiny", J, branches="cnn").init(
            jax.random.key(0), jnp.zeros((1, 8, 8, 8, J)), jnp.ones(1, bool), train=False)
    with pytest.raises(ValueError, match="unknown preset"):
        vtp_head_preset("huge", J)


@pytest.fixture(scope="module")
def tiny():
    """cpu-tiny head (2 heads, Sinkhorn), variables after one train step, inputs."""
    head = vtp_head_preset("cpu-tiny", J)
    cubes = jax.random.uniform(jax.random.key(3), (4, 8, 8, 8, J))
    valid = jnp.asarray([True, True, False, True])
    variables = jax.jit(lambda k: head.init(k, cubes, valid, train=False))(jax.random.key(4))
    traces = []

    def train_fn(v, c, key):
        traces.append(1)
        dropout, gumbel = jax.random.split(key)
        return head.apply(v, c, valid, train=True, rngs={"dropout": dropout, "gumbel": gumbel},
                          mutable=["batch_stats"])

    return head, cubes, valid, variables, jax.jit(train_fn), traces


def test_train_mode_masking_determinism_and_single_compile(tiny):
    head, cubes, valid, variables, train_fn, traces = tiny
    key = jax.random.key(7)
    out, state = train_fn(variables, cubes, key)
    assert bool(jnp.all(out >= 0.0))
    np.testing.assert_array_equal(out[2], 0.0)
    # Same keys -> same result; garbage in the masked slot changes nothing.
    out_again, _ = train_fn(variables, cubes, key)
    np.testing.assert_array_equal(out_again, out)
    out_bad, state_bad = train_fn(variables, cubes.at[2].set(9.0), key)
    np.testing.assert_allclose(out_bad, out, atol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), state, state_bad)
    # Other keys -> different dropout/Gumbel draws.
    out_other, _ = train_fn(variables, cubes, jax.random.key(8))
    assert not np.allclose(out_other, out)
    assert len(traces) == 1
    # Randomness only from explicit rngs: training without them fails.
    with pytest.raises(Exception, match="dropout|gumbel"):
        head.apply(variables, cubes, valid, train=True, mutable=["batch_stats"])


def test_eval_one_at_a_time_equals_batched(tiny):
    head, cubes, valid, variables, train_fn, _ = tiny
    _, state = train_fn(variables, cubes, jax.random.key(7))
    variables = {**variables, **state}
    evaluate = jax.jit(lambda c, m: head.apply(variables, c, m, train=False))
    batched = evaluate(cubes, valid)
    np.testing.assert_array_equal(batched[2], 0.0)
    singles = [evaluate(cubes[p:p + 1], valid[p:p + 1])[0] for p in range(4)]
    np.testing.assert_allclose(jnp.stack(singles), batched, atol=1e-5)
    # Eval is deterministic without any rng (Gumbel noise off unless stochastic_eval).
    np.testing.assert_array_equal(evaluate(cubes, valid), batched)


def test_attention_groups_for_training_only_in_training(tiny, monkeypatch):
    """The head asks ``sinkhorn_attention`` for its training grouping of query buckets
    only when training, and lets a user's ``query_groups`` option win."""
    from vtp_jax.ops import attention as att

    head, cubes, valid, variables, _, _ = tiny
    seen = []
    real = att.default_query_groups
    monkeypatch.setattr(att, "default_query_groups",
                        lambda *a, **kw: seen.append(kw["training"]) or real(*a, **kw))
    rngs = {"dropout": jax.random.key(1), "gumbel": jax.random.key(2)}
    jax.eval_shape(lambda v: head.apply(v, cubes, valid, train=True, rngs=rngs,
                                        mutable=["batch_stats"]), variables)  # traces only
    assert seen and all(seen)
    seen.clear()
    jax.eval_shape(lambda v: head.apply(v, cubes, valid, train=False), variables)
    assert seen and not any(seen)
    seen.clear()
    fixed = head.clone(attention_options={"query_groups": 2})
    jax.eval_shape(lambda v: fixed.apply(v, cubes, valid, train=False), variables)
    assert not seen


@pytest.mark.parametrize("eval_chunk", [1, 3, 4, None])
def test_eval_chunks_equal_the_whole_batch_under_jit_and_vmap(tiny, eval_chunk):
    """``eval_chunk`` scans the eval forward over chunks of proposals (3 pads 4 to 6):
    same variables, same volumes as all at once, also vmapped over frames."""
    _, cubes, valid, variables, train_fn, _ = tiny
    _, state = train_fn(variables, cubes, jax.random.key(7))
    variables = {**variables, **state}
    whole = vtp_head_preset("cpu-tiny", J, eval_chunk=None)
    head = vtp_head_preset("cpu-tiny", J, eval_chunk=eval_chunk)
    assert (jax.tree.structure(head.init(jax.random.key(0), cubes, valid, train=False))
            == jax.tree.structure(variables))
    expected = whole.apply(variables, cubes, valid, train=False)
    chunked = jax.jit(lambda c, m: head.apply(variables, c, m, train=False))
    np.testing.assert_allclose(chunked(cubes, valid), expected, atol=1e-6)
    frames = jnp.stack([cubes, cubes[::-1]]), jnp.stack([valid, valid[::-1]])
    np.testing.assert_allclose(jax.vmap(chunked)(*frames)[1], expected[::-1], atol=1e-6)
    # Gradients through the scan (e.g. saliency at eval) match the batch at once.
    grad = jax.grad(lambda c, h: jnp.sum(h.apply(variables, c, valid, train=False) ** 2))
    np.testing.assert_allclose(grad(cubes, head), grad(cubes, whole), rtol=1e-4, atol=1e-7)


def test_eval_skips_chunks_without_a_valid_proposal(tiny, monkeypatch):
    """At inference the head runs only for chunks holding a valid proposal (as the
    reference calls it only for valid slots); the skipped ones are zero, as before."""
    from vtp_jax.models.vtp_head import VTPHead

    _, cubes, valid, variables, _, _ = tiny
    ran = []
    real = VTPHead._eval_volumes

    def recording(mdl, c, v):
        jax.debug.callback(lambda m: ran.append(np.asarray(m).tolist()), v)
        return real(mdl, c, v)

    monkeypatch.setattr(VTPHead, "_eval_volumes", recording)
    head = vtp_head_preset("cpu-tiny", J, eval_chunk=1)
    whole = vtp_head_preset("cpu-tiny", J, eval_chunk=None)
    out = jax.jit(lambda c, m: head.apply(variables, c, m, train=False))(cubes, valid)
    jax.effects_barrier()
    assert ran == [[True], [True], [True]]  # slot 2 (invalid) skipped
    np.testing.assert_allclose(out, whole.apply(variables, cubes, valid, train=False),
                               atol=1e-6)
    ran.clear()
    none = jnp.zeros_like(valid)
    np.testing.assert_array_equal(head.apply(variables, cubes, none, train=False), 0.0)
    jax.effects_barrier()
    assert ran == []


def test_eval_intermediates_with_all_proposals_at_once(tiny):
    """``capture_intermediates`` at eval works with ``eval_chunk=None`` (the docstring's
    advice): the embedding's [P * X * Y * Z, E] tokens and the head's output."""
    _, cubes, valid, variables, _, _ = tiny
    head = vtp_head_preset("cpu-tiny", J, eval_chunk=None)
    out, state = head.apply(variables, cubes, valid, train=False, capture_intermediates=True)
    (embedded,) = state["intermediates"]["embedding"]["__call__"]
    assert embedded.shape == (cubes.shape[0] * 8 ** 3, head.embed_dim)
    np.testing.assert_array_equal(state["intermediates"]["__call__"][0], out)


def test_eval_chunk_must_be_positive(tiny):
    _, cubes, valid, variables, _, _ = tiny
    with pytest.raises(ValueError, match="eval_chunk must be None or >= 1, got 0"):
        vtp_head_preset("cpu-tiny", J, eval_chunk=0).apply(variables, cubes, valid,
                                                           train=False)


def test_stochastic_eval_uses_gumbel_rng(tiny):
    _, cubes, valid, variables, _, _ = tiny
    head = vtp_head_preset("cpu-tiny", J, stochastic_eval=True)
    evaluate = jax.jit(lambda k: head.apply(variables, cubes, valid, train=False,
                                            rngs={"gumbel": k}))
    a, b = evaluate(jax.random.key(0)), evaluate(jax.random.key(1))
    np.testing.assert_array_equal(evaluate(jax.random.key(0)), a)
    assert not np.allclose(a, b)
    # Scanned one at a time (the default eval_chunk) or all at once, each proposal
    # draws its own noise: the same cube twice gives two different volumes.
    twice, both = jnp.stack([cubes[0], cubes[0]]), jnp.ones(2, bool)
    for chunk in (1, None):
        out = vtp_head_preset("cpu-tiny", J, stochastic_eval=True, eval_chunk=chunk).apply(
            variables, twice, both, train=False, rngs={"gumbel": jax.random.key(0)})
        assert not np.allclose(out[0], out[1])
    with pytest.raises(Exception, match="gumbel"):
        head.apply(variables, cubes, valid, train=False)


def _blob_batch(grid, num, key):
    """[P, X, Y, Z, J] Gaussian-blob cubes and their [P, J, 3] blob centres (mm).

    The centres are interior grid nodes, so an exact answer exists at any beta.
    """
    coords = grid.coordinates_mm()  # [X, Y, Z, 3]
    idx = jax.random.randint(key, (num, J, 3), 1, grid.shape[0] - 1)
    centres = coords[idx[..., 0], idx[..., 1], idx[..., 2]]  # [P, J, 3]
    d2 = jnp.sum(jnp.square(coords[None, :, :, :, None, :]
                            - centres[:, None, None, None, :, :]), axis=-1)  # [P, X, Y, Z, J]
    return jnp.exp(-d2 / (2 * 250.0 ** 2)), centres


def test_learning_check_overfits_blobs():
    """Head + soft-argmax + L1 on a fixed batch: the loss falls >= 10x.

    beta = 1 instead of the reference 100: from a random init, beta = 100 makes the
    softmax over 8^3 voxels one-hot, whose gradient vanishes, so a short run stalls on
    plateaus; the check is about gradients reaching every part of the head.
    """
    grid = VoxelGrid((0.0, 0.0, 0.0), (2000.0, 2000.0, 2000.0), (8, 8, 8))
    head = vtp_head_preset("cpu-tiny", J)
    cubes, gt = _blob_batch(grid, 2, jax.random.key(11))
    valid, vis = jnp.ones(2, bool), jnp.ones((2, J), bool)
    variables = jax.jit(lambda k: head.init(k, cubes, valid, train=False))(jax.random.key(12))
    tx = optax.adam(3e-3)
    params, stats = variables["params"], variables["batch_stats"]
    opt_state = tx.init(params)

    @jax.jit
    def step(params, stats, opt_state, key):
        def loss_fn(params):
            dropout, gumbel = jax.random.split(key)
            vol, new = head.apply({"params": params, "batch_stats": stats}, cubes, valid,
                                  train=True, rngs={"dropout": dropout, "gumbel": gumbel},
                                  mutable=["batch_stats"])
            joints = jax.vmap(lambda v: soft_argmax(v.transpose(3, 0, 1, 2), grid, beta=1.0))(
                vol)  # [P, J, 3]
            return pose_l1_loss(joints, gt, vis, valid), new["batch_stats"]

        (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, opt_state, loss

    losses = []
    for i in range(100):
        params, stats, opt_state, loss = step(params, stats, opt_state, jax.random.key(i))
        losses.append(float(loss))
    first, last = np.mean(losses[:5]), np.mean(losses[-10:])
    assert last <= first / 10.0, (first, last)


def test_output_scale_init_starts_the_soft_argmax_near_the_cube_centre():
    """The released init (BN scale 1 on the last block) makes the beta = 100 soft-argmax
    an argmax at some voxel; output_scale_init=0.01 starts it near the centre."""
    grid = VoxelGrid((0.0, 0.0, 0.0), (2000.0, 2000.0, 2000.0), (8, 8, 8))
    cubes, _ = _blob_batch(grid, 4, jax.random.key(3))
    valid = jnp.ones(4, bool)
    dist = {}
    # Jitted: eager init and apply dispatch the head's hundreds of ops one by one.
    apply = jax.jit(lambda v: vtp_head_preset("cpu-tiny", J).apply(
        v, cubes, valid, train=True, mutable=["batch_stats"],
        rngs={"dropout": jax.random.key(5), "gumbel": jax.random.key(6)}))
    for scale in (1.0, 0.01):
        head = vtp_head_preset("cpu-tiny", J, output_scale_init=scale)
        variables = jax.jit(lambda k: head.init(k, cubes, valid, train=False))(jax.random.key(4))
        vol, _ = apply(variables)  # the scale lives in the variables: one compile
        joints = jax.vmap(lambda v: soft_argmax(v.transpose(3, 0, 1, 2), grid))(vol)
        dist[scale] = float(jnp.mean(jnp.linalg.norm(joints, axis=-1)))  # from the centre
        bn = variables["params"]["Conv3DBlock_3"]["MaskedBatchNorm_0"]["scale"]
        np.testing.assert_allclose(bn, scale, rtol=1e-6)
    assert dist[0.01] < 0.5 * dist[1.0], dist  # mm


def test_bfloat16_matmuls_keep_parameters_and_stay_close_to_float32():
    grid = VoxelGrid((0.0, 0.0, 0.0), (2000.0, 2000.0, 2000.0), (8, 8, 8))
    cubes, _ = _blob_batch(grid, 2, jax.random.key(3))
    valid = jnp.ones(2, bool)
    heads = {d: vtp_head_preset("cpu-tiny", J, matmul_dtype=d) for d in ("float32", "bfloat16")}
    variables = jax.jit(lambda k: heads["float32"].init(k, cubes, valid, train=False))(
        jax.random.key(4))
    shapes = jax.eval_shape(lambda: heads["bfloat16"].init(jax.random.key(4), cubes, valid,
                                                           train=False))
    assert jax.tree.structure(shapes) == jax.tree.structure(variables)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(shapes))
    vol = {d: jax.jit(lambda v, h=h: h.apply(v, cubes, valid, train=False))(variables)
           for d, h in heads.items()}
    scale = float(jnp.abs(vol["float32"]).max())
    err = float(jnp.abs(vol["bfloat16"] - vol["float32"]).max())
    assert 0.0 < err <= 0.02 * scale, (err, scale)  # rounded, and only by bf16 rounding

    def loss(head):
        def fn(params):
            out, _ = head.apply({**variables, "params": params}, cubes, valid, train=True,
                                mutable=["batch_stats"], rngs={"dropout": jax.random.key(5),
                                                               "gumbel": jax.random.key(6)})
            return jnp.mean(out)
        return fn

    g16 = jax.jit(jax.grad(loss(heads["bfloat16"])))(variables["params"])
    g32 = jax.jit(jax.grad(loss(heads["float32"])))(variables["params"])
    cos = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree.leaves(g16), jax.tree.leaves(g32)))
    norm = lambda t: sum(float(jnp.vdot(a, a)) for a in jax.tree.leaves(t)) ** 0.5  # noqa
    assert cos / (norm(g16) * norm(g32)) > 0.99
    with pytest.raises(ValueError, match="matmul_dtype must be one of"):
        vtp_head_preset("cpu-tiny", J, matmul_dtype="fp8").init(jax.random.key(0), cubes, valid,
                                                                train=False)


def test_decoder_convolves_its_two_branches_apart_where_winograd_runs(monkeypatch):
    """Where each half of the decoder's first conv runs in the Winograd domain (here 24
    conv and 24 transformer channels -> 16 joints on an 8^3 cube, with Winograd's voxel
    floor lowered to 256 for a quick check; at paper and released 256 + 256 -> 17 on
    32^3 and 30^3) the head convolves them apart (``conv3d.convolves_parts_apart``):
    the same parameters and, in eval and in training, the same volumes as on their
    concatenation (``tests/models/test_layers.py`` checks the gradients)."""
    from vtp_jax.ops import conv3d as conv3d_ops

    monkeypatch.setattr(conv3d_ops, "WINOGRAD_MIN_VOXELS", 256)
    head = vtp_head_preset("cpu-tiny", 16, embed_dim=24, conv_widths=(16, 24))
    cubes = jax.random.uniform(jax.random.key(0), (2, 8, 8, 8, 16))
    valid = jnp.array([True, True])
    variables = jax.jit(lambda k: head.init(k, cubes, valid, train=False))(jax.random.key(1))
    calls = []
    real = conv3d_ops.convolves_parts_apart
    monkeypatch.setattr(conv3d_ops, "convolves_parts_apart",
                        lambda *a, **k: calls.append(real(*a, **k)) or calls[-1])

    def volumes():
        train_vol, _ = head.apply(variables, cubes, valid, train=True,
                                  rngs={"dropout": jax.random.key(2),
                                        "gumbel": jax.random.key(3)},
                                  mutable=["batch_stats"])
        return head.apply(variables, cubes, valid, train=False), train_vol

    apart = jax.jit(volumes)()
    assert calls and all(calls)
    monkeypatch.setattr(conv3d_ops, "convolves_parts_apart", lambda *a, **k: False)
    together = jax.jit(volumes)()
    for a, b in zip(jax.tree.leaves(apart), jax.tree.leaves(together)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-3,
                                   atol=1e-4 * float(jnp.abs(b).max()))
