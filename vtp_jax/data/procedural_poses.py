"""A built-in procedural pose source: a parametric COCO-17 skeleton (our own code).

Small enough to live in the repo and needs no download, so the README demo and the
tests can build synthetic scenes without a real pose bank. Each pose is:

  * a body height H ~ U(1500, 1950) mm, and segment lengths / joint heights as
    fixed fractions of H (standard anthropometric ratios, Drillis-Contini / Winter:
    shoulder height 0.818 H, hip 0.530 H, upper arm 0.186 H, forearm 0.146 H,
    thigh 0.245 H, shank 0.246 H, ankle 0.039 H above the floor, ...);
  * one of three pose families driven by a few random angles: standing (small
    hip / knee / arm angles), walking (a gait phase drives opposite leg and arm
    swing, the swing knee bends), arm raising (one or both arms lifted forward or
    sideways, bent elbows);
  * a small forward lean, the person facing +x, mid-hip at x = y = 0, the lowest
    ankle at 0.039 H (feet on the floor), z up, mm.

The synthetic sampler rotates and places poses itself. The returned ``PoseBank``
has source "procedural" and licence "MIT (vtp-jax)"; all joints are visible.
"""

import numpy as np

from vtp_jax.data.pose_bank import NUM_COCO_JOINTS, PoseBank


SOURCE = "procedural"
LICENCE = "MIT (vtp-jax)"
HEIGHT_RANGE_MM = (1500.0, 1950.0)
FAMILIES = ("standing", "walking", "arm_raising")

# Fractions of body height H.
RATIOS = {
    "shoulder_height": 0.818, "hip_height": 0.530, "ankle_height": 0.039,
    "upper_arm": 0.186, "forearm": 0.146, "thigh": 0.245, "shank": 0.246,
    "shoulder_half_width": 0.090, "hip_half_width": 0.058,
    "nose_height": 0.915, "nose_forward": 0.060, "eye_height": 0.936, "eye_forward": 0.045,
    "eye_half_width": 0.018, "ear_height": 0.925, "ear_half_width": 0.043,
}


class ProceduralPoseError(ValueError):
    """Bad parameters for the procedural pose source."""


def _limb(start, length, elevation, azimuth, side):
    """[N, 3] end of a limb from ``start`` [N, 3].

    The direction hangs straight down at elevation 0, swings forward (+x) for positive
    elevation along azimuth 0 and outward (``side`` * y) along azimuth pi/2.
    """
    direction = np.stack([np.sin(elevation) * np.cos(azimuth),
                          side * np.sin(elevation) * np.sin(azimuth),
                          -np.cos(elevation)], -1)  # [N, 3]
    return start + length[:, None] * direction


def _leg_direction(flexion, abduction, side):
    """[N, 3] unit leg direction: down, swung forward by ``flexion``, outward by ``abduction``."""
    direction = np.stack([np.sin(flexion) * np.cos(abduction), side * np.sin(abduction),
                          -np.cos(flexion) * np.cos(abduction)], -1)
    return direction / np.linalg.norm(direction, axis=-1, keepdims=True)


def _angles(rng: np.random.Generator, family: np.ndarray):
    """Per-pose joint angles (radians) for the three families; each key -> [N] or [N, 2]."""
    n = family.shape[0]
    deg = np.deg2rad
    # Columns: 0 = left, 1 = right.
    hip = deg(rng.normal(0.0, 4.0, (n, 2)))
    knee = deg(rng.uniform(0.0, 10.0, (n, 2)))
    hip_abduction = deg(rng.uniform(0.0, 8.0, (n, 2)))
    arm_elevation = deg(rng.uniform(0.0, 20.0, (n, 2)))
    arm_azimuth = deg(rng.uniform(30.0, 90.0, (n, 2)))
    elbow = deg(rng.uniform(0.0, 30.0, (n, 2)))
    lean = deg(rng.normal(3.0, 3.0, n))

    walking = family == 1
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    swing = deg(rng.uniform(15.0, 30.0, n))
    sign = np.stack([np.sin(phase), -np.sin(phase)], -1)  # [N, 2] left leg forward at +
    hip = np.where(walking[:, None], swing[:, None] * sign, hip)
    # The leg swinging forward bends its knee most.
    knee = np.where(walking[:, None],
                    deg(5.0) + deg(40.0) * np.clip(np.stack([np.cos(phase), -np.cos(phase)], -1),
                                                   0.0, None), knee)
    # Arms swing opposite to the legs.
    arm_elevation = np.where(walking[:, None], -0.6 * swing[:, None] * sign, arm_elevation)
    arm_azimuth = np.where(walking[:, None], 0.0, arm_azimuth)
    elbow = np.where(walking[:, None], deg(rng.uniform(10.0, 40.0, (n, 2))), elbow)

    raising = family == 2
    both = rng.random(n) < 0.5
    which = rng.integers(0, 2, n)
    lifted = both[:, None] | (np.arange(2)[None, :] == which[:, None])  # [N, 2]
    up = raising[:, None] & lifted
    arm_elevation = np.where(up, deg(rng.uniform(60.0, 170.0, (n, 2))), arm_elevation)
    arm_azimuth = np.where(up, deg(rng.uniform(0.0, 90.0, (n, 2))), arm_azimuth)
    elbow = np.where(up, deg(rng.uniform(0.0, 90.0, (n, 2))), elbow)
    return dict(hip=hip, knee=knee, hip_abduction=hip_abduction, arm_elevation=arm_elevation,
                arm_azimuth=arm_azimuth, elbow=elbow, lean=lean)


def sample_procedural_poses(rng: np.random.Generator, num_poses: int,
                            family_probs=(0.4, 0.4, 0.2)) -> tuple[np.ndarray, np.ndarray]:
    """Samples parametric COCO-17 poses.

    Args:
      rng: generator.
      num_poses: N.
      family_probs: probabilities of (standing, walking, arm_raising).

    Returns:
      poses_mm: [N, 17, 3] COCO-17 joints, mm, z up, facing +x, mid-hip at xy = 0,
        lowest ankle 0.039 H above z = 0.
      heights_mm: [N] body heights.
    """
    probs = np.asarray(family_probs, np.float64)
    if probs.shape != (3,) or np.any(probs < 0) or not np.isclose(probs.sum(), 1.0):
        raise ProceduralPoseError(f"sample_procedural_poses: family_probs must be 3 "
                                  f"probabilities summing to 1, got {family_probs}")
    if int(num_poses) < 0:
        raise ProceduralPoseError(f"sample_procedural_poses: num_poses must be >= 0, "
                                  f"got {num_poses}")
    n = int(num_poses)
    height = rng.uniform(*HEIGHT_RANGE_MM, n)  # [N]
    family = rng.choice(3, size=n, p=probs)
    a = _angles(rng, family)
    r = {k: v * height for k, v in RATIOS.items()}  # each [N] mm
    zeros = np.zeros(n)
    pose = np.zeros((n, NUM_COCO_JOINTS, 3))
    # Local frame at the pelvis (mid-hip at the origin), upper body leaned later.
    sides = (1.0, -1.0)  # COCO left = +y (the person faces +x, z up)
    for col, side in enumerate(sides):
        hip = np.stack([zeros, side * r["hip_half_width"], zeros], -1)
        knee = hip + r["thigh"][:, None] * _leg_direction(a["hip"][:, col],
                                                          a["hip_abduction"][:, col], side)
        # The knee bends backwards; the shank stays in the thigh's abducted plane.
        ankle = knee + r["shank"][:, None] * _leg_direction(
            a["hip"][:, col] - a["knee"][:, col], a["hip_abduction"][:, col], side)
        pose[:, 11 + col], pose[:, 13 + col], pose[:, 15 + col] = hip, knee, ankle

    torso = r["shoulder_height"] - r["hip_height"]  # [N] mid-hip to mid-shoulder
    upper = np.zeros((n, 11, 3))  # COCO 0..10 before the lean, relative to mid-hip
    for col, side in enumerate(sides):
        shoulder = np.stack([zeros, side * r["shoulder_half_width"], torso], -1)
        elbow = _limb(shoulder, r["upper_arm"], a["arm_elevation"][:, col],
                      a["arm_azimuth"][:, col], side)
        wrist = _limb(elbow, r["forearm"], np.clip(a["arm_elevation"][:, col]
                                                   + a["elbow"][:, col], -np.pi, np.pi),
                      a["arm_azimuth"][:, col], side)
        upper[:, 5 + col], upper[:, 7 + col], upper[:, 9 + col] = shoulder, elbow, wrist
        upper[:, 1 + col] = np.stack([r["eye_forward"], side * r["eye_half_width"],
                                      r["eye_height"] - r["hip_height"]], -1)
        upper[:, 3 + col] = np.stack([zeros, side * r["ear_half_width"],
                                      r["ear_height"] - r["hip_height"]], -1)
    upper[:, 0] = np.stack([r["nose_forward"], zeros, r["nose_height"] - r["hip_height"]], -1)
    # Lean the upper body forward about the y axis through the mid-hip.
    c, s = np.cos(a["lean"]), np.sin(a["lean"])
    x, z = upper[..., 0], upper[..., 2]
    pose[:, :11, 0] = c[:, None] * x + s[:, None] * z
    pose[:, :11, 1] = upper[..., 1]
    pose[:, :11, 2] = -s[:, None] * x + c[:, None] * z
    # Feet on the floor: the lowest ankle at ankle height.
    lowest = np.minimum(pose[:, 15, 2], pose[:, 16, 2])
    pose[..., 2] += (r["ankle_height"] - lowest)[:, None]
    return pose, height


def procedural_pose_bank(num_poses: int = 2000, seed: int = 0,
                         family_probs=(0.4, 0.4, 0.2)) -> PoseBank:
    """A ``PoseBank`` of ``num_poses`` procedural poses (deterministic in ``seed``).

    Returns:
      PoseBank with poses_mm [N, 17, 3] (mm, z up), all joints visible, source
      "procedural", licence "MIT (vtp-jax)".
    """
    rng = np.random.default_rng(seed)
    poses, _ = sample_procedural_poses(rng, num_poses, family_probs)
    n = poses.shape[0]
    return PoseBank(poses.astype(np.float32), np.ones((n, NUM_COCO_JOINTS), bool),
                    np.zeros(n, np.int32), (SOURCE,), (LICENCE,))
