"""Joint layouts used across the package, in one place.

* COCO-17: what 2D detectors give and what the VTP models predict (Shelf, Campus,
  synthetic scenes). "l_" is the person's own left.
* 14 joints: the Shelf/Campus ground-truth order (``actorsGT.mat``) that PCP3D is
  computed in; joints 12/13 are the bottom and top of the head.
"""

COCO17_NAMES = (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder", "l_elbow",
    "r_elbow", "l_wrist", "r_wrist", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle",
    "r_ankle",
)
NUM_COCO_JOINTS = len(COCO17_NAMES)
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
