"""Joint layouts used across the package, in one place.

* COCO-17: what 2D detectors give and what the VTP models predict (Shelf, Campus,
  synthetic scenes). "l_" is the person's own left.
* 14 joints: the Shelf/Campus ground-truth order (``actorsGT.mat``) that PCP3D is
  computed in; joints 12/13 are the bottom and top of the head.
* Panoptic-15: the first 15 CMU Panoptic ``joints19`` (neck, nose, body centre, limbs)
  that the Panoptic models predict; ``panoptic15_from_coco17`` builds it from COCO-17
  (synthetic scenes are sampled from a COCO-17 pose bank).
"""

import numpy as np


COCO17_NAMES = (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder", "l_elbow",
    "r_elbow", "l_wrist", "r_wrist", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle",
    "r_ankle",
)
NUM_COCO_JOINTS = len(COCO17_NAMES)
# COCO-17 left and right hip: the root (mid-hip) of a person is their mean.
COCO17_HIPS = (11, 12)
# Left/right index pairs of COCO-17 (for flips and swaps).
COCO17_LEFT_RIGHT = ((1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16))
# Bones to draw a COCO-17 skeleton.
COCO17_BONES = ((15, 13), (13, 11), (16, 14), (14, 12), (11, 12), (5, 11), (6, 12), (5, 6),
                (5, 7), (7, 9), (6, 8), (8, 10), (1, 2), (0, 1), (0, 2), (1, 3), (2, 4))

JOINTS14_NAMES = (
    "r_ankle", "r_knee", "r_hip", "l_hip", "l_knee", "l_ankle", "r_wrist", "r_elbow",
    "r_shoulder", "l_shoulder", "l_elbow", "l_wrist", "bottom_head", "top_head",
)
NUM_JOINTS14 = len(JOINTS14_NAMES)


class SkeletonError(ValueError):
    """A joint array whose shape does not match the expected layout."""


# CMU Panoptic's 15-joint layout: the first 15 of ``joints19`` (panoptic-toolbox README),
# what VoxelPose / VTP train and evaluate on for Panoptic. Joint 2 is the root.
PANOPTIC15_NAMES = (
    "neck", "nose", "body_center", "l_shoulder", "l_elbow", "l_wrist", "l_hip", "l_knee",
    "l_ankle", "r_shoulder", "r_elbow", "r_wrist", "r_hip", "r_knee", "r_ankle",
)
NUM_PANOPTIC15_JOINTS = len(PANOPTIC15_NAMES)
PANOPTIC15_ROOT = 2  # body_center: the "center of hips" (panoptic-toolbox README)
PANOPTIC15_LEFT_RIGHT = ((3, 9), (4, 10), (5, 11), (6, 12), (7, 13), (8, 14))
# The panoptic-toolbox skeleton: neck-nose, the arms from the neck, the spine (neck to
# body centre) and the legs from the body centre.
PANOPTIC15_BONES = ((0, 1), (0, 3), (3, 4), (4, 5), (0, 2), (2, 6), (6, 7), (7, 8), (2, 12),
                    (12, 13), (13, 14), (0, 9), (9, 10), (10, 11))
# Panoptic-15 joint j = COCO-17 joint PANOPTIC15_FROM_COCO17[j]; -1: synthesised (neck,
# body centre) from the COCO joints in PANOPTIC15_SYNTHESISED.
PANOPTIC15_FROM_COCO17 = (-1, 0, -1, 5, 7, 9, 11, 13, 15, 6, 8, 10, 12, 14, 16)
PANOPTIC15_SYNTHESISED = {0: (5, 6), 2: (11, 12)}  # neck: shoulders; body centre: hips

# Joint layouts of the synthetic training data and their joint counts.
JOINT_LAYOUTS = {"coco17": NUM_COCO_JOINTS, "panoptic15": NUM_PANOPTIC15_JOINTS}


def panoptic15_from_coco17(joints_mm, vis):
    """COCO-17 joints -> the 15-joint Panoptic layout (``PANOPTIC15_NAMES``), numpy.

    The 13 body and face joints that both layouts have (nose, shoulders, elbows, wrists,
    hips, knees, ankles) are copied. The two Panoptic-only joints are synthesised by a
    rule taken from the joints' definitions, with no fitted constant:

      * neck = midpoint of the shoulders (COCO 5, 6): OpenPose's neck, which Panoptic's
        reconstruction is based on, is labelled so on COCO;
      * body centre = midpoint of the hips (COCO 11, 12): the panoptic-toolbox README
        defines joint 2 as "BodyCenter (center of hips)".

    A synthesised joint is visible iff both joints it is built from are.

    Measured on the CMU Panoptic sample (160906_band1/2, 40 frames; GT joints19 -> COCO-17
    (``pose_sources.panoptic_joints19_to_coco17_mm``) -> 15 vs the true joints19[0] / [2],
    bodies with root confidence > 0.1, joints visible in both): neck error mean 8.2 mm,
    95th percentile 13.7 mm (max 19.8, 120 bodies); body centre mean 3.0 mm, 95th
    percentile 0.005 mm (117 bodies: it is the hip midpoint except in 2 low-confidence
    (~0.16) reconstructions, 28 and 316 mm). The sample is the test set: it was only
    measured, nothing was fitted to it.

    Args:
      joints_mm: [..., 17, 3] COCO-17 joints, mm.
      vis: [..., 17] bool visibility.

    Returns:
      (joints15_mm [..., 15, 3] float64 mm, vis15 [..., 15] bool).

    Raises:
      SkeletonError: naming the shapes when they are not [..., 17, 3] and [..., 17].
    """
    joints = np.asarray(joints_mm, np.float64)
    vis = np.asarray(vis, bool)
    if joints.ndim < 2 or joints.shape[-2:] != (NUM_COCO_JOINTS, 3):
        raise SkeletonError(f"panoptic15_from_coco17: joints_mm expected [..., 17, 3] COCO-17 "
                            f"joints, got shape {joints.shape}")
    if vis.shape != joints.shape[:-1]:
        raise SkeletonError(f"panoptic15_from_coco17: vis expected shape {joints.shape[:-1]} "
                            f"(joints_mm without its last axis), got {vis.shape}")
    source = [max(j, 0) for j in PANOPTIC15_FROM_COCO17]  # placeholders for synthesised
    out = joints[..., source, :]  # [..., 15, 3]
    out_vis = vis[..., source]  # [..., 15]
    for j, (a, b) in PANOPTIC15_SYNTHESISED.items():
        out[..., j, :] = 0.5 * (joints[..., a, :] + joints[..., b, :])
        out_vis[..., j] = vis[..., a] & vis[..., b]
    return out, out_vis
