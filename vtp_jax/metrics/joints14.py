"""The 14-joint Shelf/Campus skeleton and the COCO-17 -> 14-joint conversion (numpy).

The Shelf and Campus ground truth (``actorsGT.mat``) uses 14 joints; the networks predict
COCO-17. Joints 0-11 are copied from COCO, the two head joints (12 bottom-head / neck,
13 top-head) are built from the shoulders, the nose and the ears with a dataset-specific
heuristic, exactly as the VoxelPose/VTP evaluation code does (PROTOCOLS.md section 5.2).

Also holds the PCP part table: the nine limbs ``LIMBS`` plus a tenth "torso" part from the
hip midpoint (joints 2, 3) to the neck (joint 12), and the bone groups of the per-part
breakdown table. Part indices 0..8 are ``LIMBS`` in order, part 9 is the torso.
"""

import numpy as np

from vtp_jax.skeletons import JOINTS14_NAMES, NUM_JOINTS14  # noqa: F401  (re-exported)


class MetricsInputError(ValueError):
    """An array handed to a metric has the wrong shape, dtype or values."""


NUM_COCO_JOINTS = 17
# Joints 0..11 of the 14-joint skeleton, taken from these COCO-17 indices.
COCO17_TO_JOINTS14 = (16, 14, 12, 11, 13, 15, 10, 8, 6, 5, 7, 9)
HEAD_JOINTS = (12, 13)
BODY_JOINTS = tuple(range(12))

# The nine PCP limbs (joint index pairs) are parts 0..8; part 9 is the torso.
LIMBS = ((0, 1), (1, 2), (3, 4), (4, 5), (6, 7), (7, 8), (9, 10), (10, 11), (12, 13))
# Torso part: from the midpoint of these two joints (the hips) to NECK_JOINT.
TORSO_HIP_JOINTS = (2, 3)
NECK_JOINT = 12
NUM_PARTS = len(LIMBS) + 1
PART_NAMES = (
    "r_lower_leg", "r_upper_leg", "l_upper_leg", "l_lower_leg", "r_lower_arm", "r_upper_arm",
    "l_upper_arm", "l_lower_arm", "head", "torso",
)
# Bone groups of the breakdown table -> part indices (0..8 = LIMBS, 9 = torso).
BONE_GROUPS = {
    "Head": (8,),
    "Torso": (9,),
    "Upper arms": (5, 6),
    "Lower arms": (4, 7),
    "Upper legs": (1, 2),
    "Lower legs": (0, 3),
}

DATASETS = ("shelf", "campus")
# Shelf stretches the nose offset from the shoulder midpoint along z (up) by 1.5.
_SHELF_TOP_SCALE = np.array([0.75, 0.75, 1.5])


def coco17_to_joints14(
    poses: np.ndarray, dataset: str = "shelf", alpha_head: float = 0.75
) -> np.ndarray:
    """Converts COCO-17 3D poses to the 14-joint Shelf/Campus skeleton.

    With m the shoulder midpoint (COCO 5, 6), n the nose (COCO 0), hc the ear midpoint
    (COCO 3, 4), hb = (m + hc) / 2 and ht = 2 hc - hb:
      * campus: joint 12 = hb, joint 13 = ht;
      * shelf:  t0 = m + (n - m) * (0.75, 0.75, 1.5), b0 = m + 0.5 (n - m),
        joint 13 = alpha_head t0 + (1 - alpha_head) ht,
        joint 12 = alpha_head b0 + (1 - alpha_head) hb.

    Args:
      poses: [..., 17, 3] COCO-17 joints, world mm, z up. Extra leading axes are kept.
      dataset: "shelf" or "campus" (selects the head rule).
      alpha_head: weight of the nose-based head estimate (shelf only; mmpose's
        ``alpha_head``, 0.75 in the reference code).

    Returns:
      [..., 14, 3] float64 joints in the 14-joint order ``JOINTS14_NAMES``, mm.

    References:
      VoxelPose ``shelf.py coco2shelf3D`` / ``campus.py coco2campus3D``; PROTOCOLS.md 5.2.
    """
    if dataset not in DATASETS:
        raise MetricsInputError(
            f"joints14.coco17_to_joints14: dataset must be one of {DATASETS}, got {dataset!r}")
    poses = np.asarray(poses, np.float64)
    if poses.ndim < 2 or poses.shape[-2:] != (NUM_COCO_JOINTS, 3):
        raise MetricsInputError(
            f"joints14.coco17_to_joints14: poses expected [..., 17, 3], got {poses.shape}")
    body = poses[..., COCO17_TO_JOINTS14, :]  # [..., 12, 3]
    shoulder_mid = 0.5 * (poses[..., 5, :] + poses[..., 6, :])  # [..., 3]
    ear_mid = 0.5 * (poses[..., 3, :] + poses[..., 4, :])
    head_bottom = 0.5 * (shoulder_mid + ear_mid)
    head_top = 2.0 * ear_mid - head_bottom
    if dataset == "shelf":
        nose_offset = poses[..., 0, :] - shoulder_mid
        top0 = shoulder_mid + nose_offset * _SHELF_TOP_SCALE
        bottom0 = shoulder_mid + 0.5 * nose_offset
        head_top = alpha_head * top0 + (1.0 - alpha_head) * head_top
        head_bottom = alpha_head * bottom0 + (1.0 - alpha_head) * head_bottom
    head = np.stack([head_bottom, head_top], axis=-2)  # [..., 2, 3]
    return np.concatenate([body, head], axis=-2)  # [..., 14, 3]


def joints14_to_coco17(joints14: np.ndarray) -> np.ndarray:
    """COCO-17 joints from 14-joint GT, to render input heatmaps from projected GT.

    The 12 body joints map one to one. The 14-joint GT has no face keypoints, so the
    five are placed with the face model the training poses use
    (``vtp_jax.data.mocap.layouts.face_keypoints``): up = bottom-head -> top-head, the
    skull pivot ``HEAD_TOP_ABOVE_HEAD_MM`` below the top-head joint, forward from the
    shoulders and hips. Rendering face keypoints the way the training data places them
    keeps the evaluation input in the training distribution (an earlier version put all
    five on the middle of the head segment, which no detector produces).

    Args:
      joints14: [..., 14, 3] joints, world mm, z up, in ``JOINTS14_NAMES`` order.

    Returns:
      [..., 17, 3] float32 COCO-17 joints, mm.
    """
    from vtp_jax.data.mocap.layouts import HEAD_TOP_ABOVE_HEAD_MM, face_keypoints

    joints14 = np.asarray(joints14, np.float64)
    if joints14.ndim < 2 or joints14.shape[-2:] != (NUM_JOINTS14, 3):
        raise MetricsInputError(
            f"joints14.joints14_to_coco17: joints14 expected [..., 14, 3], got {joints14.shape}")
    lead = joints14.shape[:-2]
    flat = joints14.reshape(-1, NUM_JOINTS14, 3)  # [F, 14, 3]
    out = np.zeros((flat.shape[0], NUM_COCO_JOINTS, 3), np.float64)
    out[:, list(COCO17_TO_JOINTS14)] = flat[:, :12]
    bottom, top = flat[:, 12], flat[:, 13]
    up = top - bottom
    up /= np.maximum(np.linalg.norm(up, axis=-1, keepdims=True), 1e-9)
    pivot = top - HEAD_TOP_ABOVE_HEAD_MM * up
    out[:, :5] = face_keypoints(pivot, bottom, out[:, 5], out[:, 6], out[:, 11], out[:, 12])
    return out.reshape(lead + (NUM_COCO_JOINTS, 3)).astype(np.float32)
