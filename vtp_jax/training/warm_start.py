"""Starting a run from another run's weights, and freezing parts of the network.

Two uses: fine-tuning a model trained on one rig for another (all modules, fresh
optimiser), and ablations of the pose head at a fixed budget on top of one shared,
frozen Cuboid Proposal Network (``init_modules=("cpn",)``, ``freeze=("cpn",)``), so
that head variants differ only in the head.

Modules are the top-level entries of the parameter tree (``cpn``, ``head``, ...).
A frozen module gets no gradient (``stop_gradient`` on its parameters, so XLA drops
its backward pass), no optimiser update or Adam state (``optax.set_to_zero``) and
keeps its BatchNorm running statistics.
"""

from collections.abc import Callable, Mapping, Sequence

import jax
import optax


class WarmStartError(ValueError):
    """The source run does not fit the network being trained."""


COLLECTIONS = ("params", "batch_stats")


def _check_modules(tree: Mapping, modules: Sequence[str], *, what: str, source: str) -> None:
    missing = [m for m in modules if m not in tree.get("params", {})]
    if missing:
        raise WarmStartError(f"{source}: {what} names module(s) {missing}, but the parameter "
                             f"tree has only {sorted(tree.get('params', {}))}")


def warm_start_init_fn(init_fn: Callable, source_variables: Mapping, *, source: str,
                       modules: Sequence[str] = ()) -> Callable:
    """``init_fn`` whose output takes ``modules`` (all shared ones when empty) from
    ``source_variables`` ({"params", "batch_stats"} of the source run).

    Every copied leaf must have the shape and dtype of the fresh one: a mismatch raises
    ``WarmStartError`` naming ``source``, the module and the leaf path.
    """
    modules = tuple(modules)

    def wrapped(key):
        fresh = init_fn(key)
        names = modules or tuple(m for m in fresh["params"] if m in source_variables["params"])
        _check_modules(source_variables, names, what="train.init_modules", source=source)
        _check_modules(fresh, names, what="train.init_modules", source="the configured model")
        out = {c: dict(fresh.get(c, {})) for c in COLLECTIONS}
        for collection in COLLECTIONS:
            for name in names:
                if name not in fresh.get(collection, {}):
                    continue
                new, old = fresh[collection][name], source_variables[collection][name]
                _check_same_structure(new, old, f"{source}: {collection}/{name}")
                out[collection][name] = old
        return out

    return wrapped


def _check_same_structure(fresh, loaded, where: str) -> None:
    fresh_paths = dict(jax.tree_util.tree_flatten_with_path(fresh)[0])
    loaded_paths = dict(jax.tree_util.tree_flatten_with_path(loaded)[0])
    if set(fresh_paths) != set(loaded_paths):
        only_new = sorted(map(jax.tree_util.keystr, set(fresh_paths) - set(loaded_paths)))[:3]
        only_old = sorted(map(jax.tree_util.keystr, set(loaded_paths) - set(fresh_paths)))[:3]
        raise WarmStartError(f"{where}: the source has a different architecture (only in "
                             f"the new model: {only_new}; only in the source: {only_old})")
    for path, leaf in fresh_paths.items():
        old = loaded_paths[path]
        if tuple(leaf.shape) != tuple(old.shape) or leaf.dtype != old.dtype:
            raise WarmStartError(f"{where}{jax.tree_util.keystr(path)}: expected "
                                 f"{tuple(leaf.shape)} {leaf.dtype} as in the configured "
                                 f"model, the source has {tuple(old.shape)} {old.dtype}")


def freeze_loss_fn(loss_fn: Callable, frozen: Sequence[str]) -> Callable:
    """``loss_fn`` with no gradient into, and no BatchNorm update of, ``frozen``."""
    frozen = tuple(frozen)
    if not frozen:
        return loss_fn

    def wrapped(params, batch_stats, batch, key, step):
        _check_modules({"params": params}, frozen, what="train.freeze", source="the model")
        params = {name: jax.lax.stop_gradient(p) if name in frozen else p
                  for name, p in params.items()}
        loss, (new_stats, metrics) = loss_fn(params, batch_stats, batch, key, step)
        # A frozen module may not have run at all (no entry in new_stats).
        new_stats = {name: batch_stats[name] if name in frozen else new_stats.get(name, s)
                     for name, s in batch_stats.items()}
        return loss, (new_stats, metrics)

    return wrapped


def freeze_optimizer(tx: optax.GradientTransformation,
                     frozen: Sequence[str]) -> optax.GradientTransformation:
    """``tx`` on the trainable modules, ``optax.set_to_zero`` (no state) on ``frozen``."""
    frozen = tuple(frozen)
    if not frozen:
        return tx

    def labels(params):
        _check_modules({"params": params}, frozen, what="train.freeze", source="the model")
        return {name: jax.tree.map(lambda _, n=name: "frozen" if n in frozen else "train", p)
                for name, p in params.items()}

    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
