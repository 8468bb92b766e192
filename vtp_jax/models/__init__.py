"""Thin Flax Linen modules over the pure ops."""
