"""Data: calibration and release-format readers, pose banks, synthetic scenes,
heatmap rendering and batch iterators (numpy side of the pipeline)."""
