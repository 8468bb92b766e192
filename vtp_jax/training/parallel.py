"""Data parallelism with ``jax.sharding``: a 1-D device mesh over the batch axis.

The train step is jitted once with the batch sharded as ``P("batch")`` and the state
replicated (``P()``); XLA inserts the gradient all-reduce, and a plain ``jnp.mean`` over the
batch axis (e.g. BatchNorm statistics) is a global mean over all devices. The same code runs
on 1 CPU, N GPUs of one host, or several hosts.

Multi-host: call :func:`maybe_initialize_distributed` first thing in the entry point (before
any other JAX call). It calls ``jax.distributed.initialize`` when ``JAX_COORDINATOR_ADDRESS``
("host:port" of process 0), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` are set (optionally
``JAX_LOCAL_DEVICE_IDS``), or with auto-detection when ``VTP_DISTRIBUTED=auto`` (SLURM, Open
MPI, Cloud TPU). Each process then feeds its own slice of the global batch (``batch_fn``
returns ``global_batch // jax.process_count()`` rows); :func:`shard_batch` assembles the
global array.
"""

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


BATCH_AXIS = "batch"


def maybe_initialize_distributed() -> bool:
    """Initialises multi-host JAX from the environment; returns whether it did.

    Reads ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` (all three
    needed), or ``VTP_DISTRIBUTED=auto`` for cluster auto-detection. A no-op when none is set
    or when already initialised.
    """
    if jax.distributed.is_initialized():
        return False
    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address:
        missing = [v for v in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if v not in os.environ]
        if missing:
            raise ValueError(
                f"JAX_COORDINATOR_ADDRESS={address!r} is set but {missing} are not; set all of "
                "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID"
            )
        jax.distributed.initialize(
            coordinator_address=address,
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
        return True
    if os.environ.get("VTP_DISTRIBUTED") == "auto":
        jax.distributed.initialize()
        return True
    return False


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices`` (default: all global devices)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("make_mesh: empty device list")
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over the mesh."""
    return NamedSharding(mesh, P(BATCH_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """Full copy on every device of the mesh."""
    return NamedSharding(mesh, P())


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Places a host batch (this process's rows) as global arrays split over ``"batch"``.

    Args:
        batch: pytree of numpy arrays with leading axis B_local = B / process_count.
        mesh: from :func:`make_mesh`.

    Returns:
        The same pytree of ``jax.Array`` with global leading axis B.

    Raises:
        ValueError: a leaf's leading axis is not divisible by the local device count.
    """
    sharding = batch_sharding(mesh)
    local = len([d for d in mesh.devices.flat if d.process_index == jax.process_index()])

    def put(path, x):
        x = np.asarray(x)
        if x.ndim == 0 or x.shape[0] % local:
            raise ValueError(
                f"shard_batch: batch field {jax.tree_util.keystr(path)} has shape {x.shape}; "
                f"expected a leading batch axis divisible by the {local} local devices"
            )
        return jax.make_array_from_process_local_data(sharding, x)

    return jax.tree_util.tree_map_with_path(put, batch)


def replicate(tree, mesh: Mesh):
    """Copies a pytree (of arrays) to every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))
