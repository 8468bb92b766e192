"""Training: state, optimisers, jitted steps, loop, checkpointing."""
