"""Body-shape augmentation of bank poses for synthetic scenes (a departure from the
reference, which places the Panoptic training poses unchanged; PROTOCOLS.md 4).

Why: a pose bank built from motion-capture skeletons inherits each rig's joint
definitions and its actors' sizes. In ours (``runs/banks/mocap.npz``) the median
shoulder height is 1.23 m (Bandai-Namco) to 1.47 m (CMU iClone) and the mid-hip to
shoulder-midpoint height 0.38-0.50 m, while people annotated by hand or by a COCO
detector (shoulder at the humerus head, hip at the visible hip) are taller in the
torso: the six Panoptic training poses of the reference in the VoxelPose fixtures
(``panoptic_training_pose.pkl``) have 0.48-0.61 m from mid-hip to shoulders and the
nose 140-198 mm above the shoulders, the Campus annotations 0.58-0.74 m. A head
trained on the bank alone learns the bank's proportions as a prior and places the
faces of such people too low (found on Campus: face keypoints 0.2-0.3 m low, head PCP
22-57 % for two of the three actors, every other part >= 84 %). Drawing each training
person's proportions from wide ranges makes the head read them from the heatmaps.

Per person (COCO-17, mm, z up; H = mid-hip, the mean of joints 11 and 12; S = the
shoulder midpoint, joints 5 and 6):
  1. torso: the upper body (joints 0-10: face, shoulders, arms) moves by
     (t - 1)(S - H), t ~ U(torso_scale): the hip-to-shoulder vector is scaled by t;
     neck: the face (joints 0-4, centroid F) then moves by (k - 1)(F - S),
     k ~ U(neck_scale) (the bank's faces sit 90-130 mm above the shoulder midpoint,
     a person's nose about 180-250 mm);
  2. legs: knees and ankles (13-16) are scaled about H by l ~ U(leg_scale);
  3. height: the whole person is scaled by s ~ U(height_scale) about the point
     (H_x, H_y, lowest ankle z);
  4. the person is shifted vertically so its lowest ankle keeps its height (feet on the
     floor).
The draws are one ``rng.uniform`` call of shape [n, 4] per scene, so a scene with the
augmentation off draws nothing and is the same as before the augmentation existed.

Note: n people, 17 COCO joints.
"""

import dataclasses

import numpy as np

from vtp_jax import skeletons

_UPPER_BODY = tuple(range(11))  # face, shoulders, elbows, wrists
_FACE = (0, 1, 2, 3, 4)  # nose, eyes, ears
_LOWER_LEGS = (13, 14, 15, 16)  # knees, ankles
_ANKLES = (15, 16)
_HIPS = skeletons.COCO17_HIPS
_SHOULDERS = (5, 6)


class BodyShapeError(ValueError):
    """Bad body-shape ranges or poses."""


def _check_range(name: str, value) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not 0.0 < lo <= hi:
        raise BodyShapeError(f"BodyShape.{name}: expected 0 < lo <= hi (a scale factor), "
                             f"got {tuple(value)}")
    return lo, hi


@dataclasses.dataclass(frozen=True)
class BodyShape:
    """Ranges (lo, hi) of the uniform per-person scale factors; (1, 1) switches one off.

    Attributes:
      height_scale: whole-body scale about the floor point under the mid-hip.
      torso_scale: scale of the mid-hip -> shoulder-midpoint vector (upper body moved).
      neck_scale: scale of the shoulder-midpoint -> face-centroid vector (face moved).
      leg_scale: scale of knees and ankles about the mid-hip.
    """

    height_scale: tuple[float, float] = (0.9, 1.15)
    torso_scale: tuple[float, float] = (0.95, 1.6)
    neck_scale: tuple[float, float] = (1.0, 2.2)
    leg_scale: tuple[float, float] = (0.9, 1.3)

    def __post_init__(self):
        for name in ("height_scale", "torso_scale", "neck_scale", "leg_scale"):
            object.__setattr__(self, name, _check_range(name, getattr(self, name)))

    def sample(self, rng: np.random.Generator, num_people: int) -> np.ndarray:
        """[n, 4] (height, torso, neck, leg) factors, one ``rng.uniform`` call."""
        ranges = np.array([self.height_scale, self.torso_scale, self.neck_scale,
                           self.leg_scale])  # [4, 2]
        return rng.uniform(ranges[:, 0], ranges[:, 1], size=(int(num_people), 4))

    def apply(self, rng: np.random.Generator, joints_mm: np.ndarray) -> np.ndarray:
        """Draws factors and reshapes ``joints_mm`` [n, 17, 3]; returns a new array."""
        joints = np.asarray(joints_mm, np.float64)
        return reshape_bodies(joints, self.sample(rng, joints.shape[0]))


def reshape_bodies(joints_mm: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """Steps 1-4 of the module docstring with given factors.

    Args:
      joints_mm: [n, 17, 3] COCO-17 people, world mm, z up.
      factors: [n, 4] (height, torso, neck, leg) scale factors.

    Returns:
      [n, 17, 3] float64 reshaped people (the input is not modified).
    """
    joints = np.array(joints_mm, np.float64)  # a copy
    factors = np.asarray(factors, np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (17, 3):
        raise BodyShapeError(f"reshape_bodies: joints_mm expected [n, 17, 3] COCO-17, got "
                             f"{joints.shape}")
    if factors.shape != (joints.shape[0], 4) or not np.all(factors > 0):
        raise BodyShapeError(f"reshape_bodies: factors expected positive [{joints.shape[0]}, "
                             f"4], got {factors.shape}")
    height, torso, neck, leg = (factors[:, k, None, None] for k in range(4))  # [n, 1, 1]
    floor_z = joints[:, list(_ANKLES), 2].min(axis=1)  # [n]
    hip = joints[:, list(_HIPS)].mean(axis=1, keepdims=True)  # [n, 1, 3]
    shoulder = joints[:, list(_SHOULDERS)].mean(axis=1, keepdims=True)
    joints[:, list(_UPPER_BODY)] += (torso - 1.0) * (shoulder - hip)
    shoulder = joints[:, list(_SHOULDERS)].mean(axis=1, keepdims=True)
    face = joints[:, list(_FACE)].mean(axis=1, keepdims=True)
    joints[:, list(_FACE)] += (neck - 1.0) * (face - shoulder)
    joints[:, list(_LOWER_LEGS)] = hip + leg * (joints[:, list(_LOWER_LEGS)] - hip)
    pivot = np.concatenate([hip[:, :, :2], floor_z[:, None, None]], axis=-1)  # [n, 1, 3]
    joints = pivot + height * (joints - pivot)
    joints[..., 2] += (floor_z - joints[:, list(_ANKLES), 2].min(axis=1))[:, None]
    return joints
