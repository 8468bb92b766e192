"""Motion-capture readers (BVH, ASF/AMC), numpy forward kinematics and the COCO-17 layouts of
the rigs used to build pose banks (see vtp_jax.data.pose_sources)."""
