"""Data parallelism: 2 forced CPU devices give the 1-device result; mesh/sharding helpers."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import _toy_train as toy
from vtp_jax.training import parallel


HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parents[1]
NUM_STEPS = 4

TWO_DEVICE_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    import _toy_train as toy
    from vtp_jax.training import parallel
    assert len(jax.devices()) == 2, jax.devices()
    state = toy.run(sys.argv[1], num_steps=int(sys.argv[2]), devices=2)
    np.savez(sys.argv[3], **toy.flat_state(state))
    mesh = parallel.make_mesh()
    batch = parallel.shard_batch(toy.make_batch_fn(4)(0), mesh)
    leaf = jax.tree.leaves(state.params)[0]
    print(json.dumps({
        "batch_shards": sorted(s.data.shape[0] for s in batch["x"].addressable_shards),
        "batch_devices": len(batch["x"].sharding.device_set),
        "param_devices": len(leaf.sharding.device_set),
        "param_replicated": leaf.sharding.is_fully_replicated,
    }))
""")


def test_two_devices_match_one_device(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "PYTHONPATH": os.pathsep.join([str(HERE), str(REPO), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run(
        [sys.executable, "-c", TWO_DEVICE_SCRIPT, str(tmp_path / "two"), str(NUM_STEPS),
         str(tmp_path / "two.npz")],
        env=env, cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout.strip().splitlines()[-1])
    assert info == {"batch_shards": [2, 2], "batch_devices": 2, "param_devices": 2,
                    "param_replicated": True}
    two = dict(np.load(tmp_path / "two.npz"))
    one = toy.flat_state(toy.run(tmp_path / "one", num_steps=NUM_STEPS, devices=1))
    assert sorted(two) == sorted(one)
    for name in one:
        # Same global batch, global BatchNorm statistics; only the reduction order differs.
        np.testing.assert_allclose(two[name], one[name], rtol=1e-5, atol=1e-6, err_msg=name)


def test_mesh_shard_replicate_single_device():
    mesh = parallel.make_mesh()
    assert mesh.axis_names == ("batch",) and mesh.devices.size == len(jax.devices())
    batch = parallel.shard_batch({"x": np.ones((4, 3), np.float32)}, mesh)
    np.testing.assert_array_equal(np.asarray(batch["x"]), np.ones((4, 3)))
    assert batch["x"].sharding.spec == jax.sharding.PartitionSpec("batch")
    tree = parallel.replicate({"w": np.arange(3.0)}, mesh)
    assert tree["w"].sharding.is_fully_replicated


def test_shard_batch_bad_input():
    mesh = parallel.make_mesh()
    with pytest.raises(ValueError, match=r"batch field \['y'\] has shape \(\)"):
        parallel.shard_batch({"x": np.ones((2, 3)), "y": np.float32(1.0)}, mesh)
    with pytest.raises(ValueError, match="empty device list"):
        parallel.make_mesh([])


def test_maybe_initialize_distributed_from_env(monkeypatch):
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
                 "VTP_DISTRIBUTED"):
        monkeypatch.delenv(name, raising=False)
    assert parallel.maybe_initialize_distributed() is False  # single process: no-op
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1234")
    with pytest.raises(ValueError, match=r"\['JAX_NUM_PROCESSES', 'JAX_PROCESS_ID'\] are not"):
        parallel.maybe_initialize_distributed()
