"""vtp_jax.cpu_threefry: the unrolled CPU lowering draws exactly JAX's bits, compiles
without a loop, and its switch and fallback leave JAX's own lowering in place.

The lowering is registered for the whole process, so those checks run in subprocesses."""

import json

import pytest

from vtp_jax import cpu_threefry

from conftest import run_python


# Draws with JAX's CPU lowering, then with the unrolled one (new jitted functions, so
# nothing is reused from JAX's caches), and reports whether the bits and the compiled
# programs' loops agree.
_PROBE = """
import json
import jax, jax.numpy as jnp, numpy as np
from vtp_jax import cpu_threefry

def draws(key):
    k1, k2 = jax.random.split(jax.random.fold_in(key, 7))
    return [jax.random.bits(k1, (3, 1001)),
            jax.random.uniform(k2, (4096, 17)),
            jax.random.bernoulli(key, 0.9, (27000,)),
            jax.random.gumbel(k1, (2, 64, 64)),
            jax.random.normal(k2, (5,), jnp.float32),
            jax.random.key_data(jax.random.split(key, 33))]

key = jax.random.key(2026)
fns = [jax.jit(lambda k: draws(k)) for _ in range(2)]
rolled_hlo = fns[0].lower(key).compile().as_text()
rolled = [np.asarray(x) for x in fns[0](key)]
applied = {apply}
if applied:
    applied = cpu_threefry.unroll_cpu_threefry()
unrolled_hlo = fns[1].lower(key).compile().as_text()
unrolled = [np.asarray(x) for x in fns[1](key)]
print(json.dumps(dict(
    applied=applied,
    same_bits=all(np.array_equal(a, b) for a, b in zip(rolled, unrolled)),
    rolled_loops=rolled_hlo.count(" while("),
    unrolled_loops=unrolled_hlo.count(" while("))))
"""


def _probe(apply: bool, env_switch: str | None = None) -> dict:
    done = run_python(_PROBE.format(apply=apply), {cpu_threefry.ENV_SWITCH: env_switch},
                      timeout=300)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_unrolled_lowering_draws_the_same_bits_without_loops():
    got = _probe(apply=True)
    assert got["applied"] is True
    assert got["same_bits"], "the unrolled threefry drew other bits than JAX's lowering"
    assert got["rolled_loops"] > 0, "JAX's CPU lowering no longer loops: module doc stale"
    assert got["unrolled_loops"] == 0


def test_switch_off_keeps_jax_lowering():
    got = _probe(apply=True, env_switch="0")
    assert got["applied"] is False
    assert got["unrolled_loops"] == got["rolled_loops"] > 0


def test_missing_internals_warn_and_change_nothing(monkeypatch):
    def moved():
        raise AttributeError("module 'threefry2x32' has no attribute 'threefry2x32_p'")

    monkeypatch.delenv(cpu_threefry.ENV_SWITCH, raising=False)
    monkeypatch.setattr(cpu_threefry, "_internals", moved)
    with pytest.warns(RuntimeWarning, match="keeps JAX's rolled CPU lowering"):
        assert cpu_threefry.unroll_cpu_threefry() is False
