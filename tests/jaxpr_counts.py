"""How often a primitive occurs in the jaxpr of a call, nested jaxprs included (jit,
custom_jvp/vjp, scan, cond bodies): tests that check how an op is split into parts."""

import jax
import jax.extend


def count_primitive(fn, name: str, *args) -> int:
    """Equations of primitive ``name`` in ``jax.make_jaxpr(fn)(*args)``, recursively."""
    def count(jaxpr) -> int:
        n = 0
        for eqn in jaxpr.eqns:
            n += eqn.primitive.name == name
            n += sum(count(sub) for sub in jax.extend.core.jaxprs_in_params(eqn.params))
        return n

    return count(jax.make_jaxpr(fn)(*args).jaxpr)
