"""Evaluation metrics as pure numpy functions (PCP3D, MPJPE, Panoptic AP)."""
