"""Pure array operations (jax.numpy only, no Flax): Sinkhorn sorting,
bucketed attention, soft-argmax, 3D NMS, proposal matching."""
