"""Optimiser factory against a numpy Adam reference, schedules, and the CPN loss weights."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vtp_jax.training import optim


def test_cpn_loss_weight_every_n():
    steps = np.arange(12)
    got = np.asarray(jax.vmap(lambda s: optim.cpn_loss_weight(s, "every_n", 4))(steps))
    want = np.array([1.0 if (s + 1) % 4 == 0 else 0.0 for s in steps])  # reference (i+1) % 4
    np.testing.assert_array_equal(got, want)
    jitted = jax.jit(optim.cpn_loss_weight, static_argnums=(1, 2))
    assert [float(jitted(s, "every_n", 4)) for s in range(8)] == list(want[:8])
    assert all(float(optim.cpn_loss_weight(s, "summed")) == 1.0 for s in range(5))
    assert [float(optim.cpn_loss_weight(s, "every_n", 2)) for s in range(4)] == [0, 1, 0, 1]


def test_cpn_loss_weight_bad_input():
    with pytest.raises(ValueError, match="schedule must be one of"):
        optim.cpn_loss_weight(0, "sometimes")
    with pytest.raises(ValueError, match="n must be >= 1"):
        optim.cpn_loss_weight(0, "every_n", 0)


def _numpy_adam(params, grads_seq, lr_fn, *, clip=None, weight_decay=0.0,
                b1=0.9, b2=0.999, eps=1e-8):
    """Independent Adam/AdamW (decoupled decay on ndim > 1 leaves), per-leaf numpy loops."""
    names = sorted(params)
    p = {k: np.array(params[k], np.float64) for k in names}
    m = {k: np.zeros_like(p[k]) for k in names}
    v = {k: np.zeros_like(p[k]) for k in names}
    for t, grads in enumerate(grads_seq, start=1):
        g = {k: np.array(grads[k], np.float64) for k in names}
        if clip is not None:
            norm = math.sqrt(sum(float(np.sum(g[k] ** 2)) for k in names))
            if norm > clip:
                g = {k: g[k] * clip / norm for k in names}
        lr = lr_fn(t - 1)
        for k in names:
            m[k] = b1 * m[k] + (1 - b1) * g[k]
            v[k] = b2 * v[k] + (1 - b2) * g[k] ** 2
            update = (m[k] / (1 - b1**t)) / (np.sqrt(v[k] / (1 - b2**t)) + eps)
            if weight_decay and p[k].ndim > 1:
                update = update + weight_decay * p[k]
            p[k] = p[k] - lr * update
    return p


def _run(tx, params, grads_seq):
    state = tx.init(params)
    for grads in grads_seq:
        updates, state = tx.update(grads, state, params)
        params = optax.apply_updates(params, updates)
    return params


def _cosine(lr, total):
    return lambda t: lr * 0.5 * (1 + math.cos(math.pi * min(t, total) / total))


def _warmup_cosine(lr, warmup, total):
    def fn(t):
        if t < warmup:
            return lr * t / warmup
        return lr * 0.5 * (1 + math.cos(math.pi * (t - warmup) / (total - warmup)))

    return fn


@pytest.mark.parametrize(
    ("kwargs", "lr_fn", "ref_kwargs"),
    [
        ({}, lambda t: 1e-4, {}),  # the reference: Adam, constant 1e-4
        ({"schedule": "cosine", "learning_rate": 1e-2, "total_steps": 6}, _cosine(1e-2, 6), {}),
        ({"schedule": "warmup_cosine", "learning_rate": 1e-2, "total_steps": 6,
          "warmup_steps": 2}, _warmup_cosine(1e-2, 2, 6), {}),
        ({"schedule": "step", "learning_rate": 1e-2, "step_boundaries": (2, 4)},
         lambda t: 1e-2 * 0.1 ** ((t >= 2) + (t >= 4)), {}),
        ({"learning_rate": 1e-2, "clip_norm": 0.5}, lambda t: 1e-2, {"clip": 0.5}),
        ({"learning_rate": 1e-2, "weight_decay": 0.1}, lambda t: 1e-2, {"weight_decay": 0.1}),
    ],
)
def test_make_optimizer_matches_numpy_adam(getkey, kwargs, lr_fn, ref_kwargs):
    params = {"kernel": jax.random.normal(getkey(), (3, 2)), "bias": jnp.ones((2,))}
    grads_seq = [
        {"kernel": s * jax.random.normal(getkey(), (3, 2)), "bias": s * jnp.arange(2.0)}
        for s in (1.0, 3.0, 0.2, 2.0, 1.0, 0.5)
    ]
    got = _run(optim.make_optimizer(**kwargs), params, grads_seq)
    want = _numpy_adam(params, grads_seq, lr_fn, **ref_kwargs)
    for name in want:
        np.testing.assert_allclose(np.asarray(got[name]), want[name], rtol=1e-5, atol=1e-6)


def test_every_n_zero_grad_steps_still_move_cpn_params():
    """torch 1.4 semantics: a zero CPN gradient still moves CPN params through Adam moments."""
    tx = optim.make_optimizer(learning_rate=0.1, cpn_schedule="every_n")
    params = {"cpn": jnp.ones((2,)), "prn": jnp.ones((2,))}
    state = tx.init(params)
    for step in range(2):
        weight = optim.cpn_loss_weight(step + 3, "every_n", 4)  # steps 3 (on), 4 (off)
        grads = {"cpn": weight * jnp.ones((2,)), "prn": jnp.ones((2,))}
        before = params["cpn"]
        updates, state = tx.update(grads, state, params)
        params = optax.apply_updates(params, updates)
        assert not np.allclose(np.asarray(params["cpn"]), np.asarray(before))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"schedule": "linear"}, "schedule must be one of"),
        ({"schedule": "cosine"}, "needs total_steps > warmup_steps"),
        ({"schedule": "warmup_cosine", "total_steps": 5, "warmup_steps": 5}, "total_steps > w"),
        ({"schedule": "step"}, "needs step_boundaries"),
        ({"cpn_schedule": "often"}, "cpn_schedule must be one of"),
        ({"cpn_every_n": 0}, "cpn_every_n must be >= 1"),
        ({"clip_norm": 0.0}, "clip_norm must be > 0"),
    ],
)
def test_make_optimizer_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        optim.make_optimizer(**kwargs)


def test_every_n_requires_cpn_params():
    tx = optim.make_optimizer(cpn_schedule="every_n", cpn_param_prefix="cpn")
    with pytest.raises(ValueError, match=r"no top-level parameter collection starts with"):
        tx.init({"backbone": jnp.ones(2), "prn_head": jnp.ones(2)})
    tx.init({"cpn_head": jnp.ones(2), "prn_head": jnp.ones(2)})  # fine
