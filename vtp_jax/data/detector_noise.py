"""Realistic 2D-detector noise for synthetic input heatmaps (issue 8).

The reference renders synthetic heatmaps from exact projections (PROTOCOLS.md 4:
"no positional noise"), while at test time the heatmaps come from a real 2D
detector, whose errors are of a few known kinds. Each kind is a seeded function
(``np.random.Generator`` first) acting on the 2D joints of one view before
rendering, with its own switch / rate in ``DetectorNoise``:

  * ``jitter_joints``: Gaussian localisation error, std in ORIGINAL-image px.
  * ``drop_joints``: missed joints, each visible joint lost with probability p.
  * ``swap_limbs``: left/right confusion: with probability p a person's arm or leg
    (elbow+wrist, or knee+ankle) swaps sides, as detectors do for crossed or
    side-on limbs.
  * ``truncate_people``: partial people: with probability p a person loses the
    lower legs (knees, ankles) or the whole lower body (hips too), as behind a
    table or at the image border.
  * ``add_false_positive``: with probability p per view an extra, low-amplitude
    skeleton (a plausible 2D pose supplied by the caller, e.g. another projected
    bank pose at a random place) is appended.

The joint ids of the limb swaps and truncations depend on the joint layout
(``vtp_jax.skeletons.JOINT_LAYOUTS``): ``LIMB_GROUPS[layout]``, picked by
``DetectorNoise.apply(..., joint_layout=)``; the module constants are COCO-17's.

Defaults are modest; ``DetectorNoise.none()`` switches everything off.
Note: P people, J joints (COCO-17 or Panoptic-15).
"""

import dataclasses

import numpy as np

from vtp_jax.skeletons import COCO17_NAMES, JOINT_LAYOUTS, PANOPTIC15_NAMES


@dataclasses.dataclass(frozen=True)
class LimbGroups:
    """Joint ids of one layout used by the limb swap and the truncation.

    Attributes:
      arm_pairs: (left, right) elbow and wrist pairs.
      leg_pairs: (left, right) knee and ankle pairs.
      lower_legs: knees and ankles.
      lower_body: hips, knees, ankles (and the body centre where the layout has one:
        it is the centre of the hips, so it is hidden with them).
    """

    arm_pairs: tuple[tuple[int, int], ...]
    leg_pairs: tuple[tuple[int, int], ...]
    lower_legs: tuple[int, ...]
    lower_body: tuple[int, ...]


def _limb_groups(names) -> LimbGroups:
    """``LimbGroups`` from a layout's joint names, so the ids cannot go out of step."""
    ids = {n: i for i, n in enumerate(names)}

    def pairs(*parts):
        return tuple((ids[f"l_{p}"], ids[f"r_{p}"]) for p in parts)

    lower_legs = tuple(sorted(ids[f"{s}_{p}"] for s in "lr" for p in ("knee", "ankle")))
    hips = [ids[f"{s}_hip"] for s in "lr"] + [ids[n] for n in ("body_center",) if n in ids]
    return LimbGroups(pairs("elbow", "wrist"), pairs("knee", "ankle"), lower_legs,
                      tuple(sorted(hips + list(lower_legs))))


LIMB_GROUPS = {"coco17": _limb_groups(COCO17_NAMES),
               "panoptic15": _limb_groups(PANOPTIC15_NAMES)}

# COCO-17 left/right pairs of the distal limb joints.
ARM_PAIRS = LIMB_GROUPS["coco17"].arm_pairs  # ((7, 8), (9, 10)): elbows, wrists
LEG_PAIRS = LIMB_GROUPS["coco17"].leg_pairs  # ((13, 14), (15, 16)): knees, ankles
LOWER_LEGS = LIMB_GROUPS["coco17"].lower_legs  # (13, 14, 15, 16)
LOWER_BODY = LIMB_GROUPS["coco17"].lower_body  # (11, 12, 13, 14, 15, 16)


class DetectorNoiseError(ValueError):
    """Bad detector-noise parameters or inputs."""


def _check_prob(name, p):
    if not 0.0 <= p <= 1.0:
        raise DetectorNoiseError(f"DetectorNoise.{name}: expected a probability in [0, 1], got {p}")


@dataclasses.dataclass(frozen=True)
class DetectorNoise:
    """Switches and rates of the 2D detector-noise augmentations (0 = off).

    Attributes:
      jitter_std_px: std of the Gaussian joint jitter, original-image px.
      missed_joint_prob: per visible joint, probability of being missed.
      limb_swap_prob: per person and view, probability of one left/right limb swap.
      partial_person_prob: per person and view, probability of losing the lower
        legs or the lower body (each half of the time).
      false_positive_prob: per view, probability of one false-positive skeleton.
      false_positive_amplitude: (lo, hi) uniform peak amplitude of false positives.
    """

    jitter_std_px: float = 2.0
    missed_joint_prob: float = 0.02
    limb_swap_prob: float = 0.02
    partial_person_prob: float = 0.03
    false_positive_prob: float = 0.05
    false_positive_amplitude: tuple[float, float] = (0.2, 0.5)

    def __post_init__(self):
        if not (np.isfinite(self.jitter_std_px) and self.jitter_std_px >= 0):
            raise DetectorNoiseError(
                f"DetectorNoise.jitter_std_px: expected >= 0 px, got {self.jitter_std_px}")
        for name in ("missed_joint_prob", "limb_swap_prob", "partial_person_prob",
                     "false_positive_prob"):
            _check_prob(name, getattr(self, name))
        lo, hi = self.false_positive_amplitude
        if not 0.0 <= lo <= hi <= 1.0:
            raise DetectorNoiseError(f"DetectorNoise.false_positive_amplitude: expected "
                                     f"0 <= lo <= hi <= 1, got {(lo, hi)}")

    @classmethod
    def none(cls) -> "DetectorNoise":
        """All augmentations off."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)

    def apply(self, rng: np.random.Generator, joints_uv, visible, amplitude,
              false_positive_uv=None, false_positive_visible=None, *,
              joint_layout: str = "coco17"):
        """Applies every enabled augmentation to one view's people.

        Args:
          rng: the sample's generator.
          joints_uv: [P, J, 2] original-image px.
          visible: [P, J] bool 2D visibility.
          amplitude: [P, J] peak amplitudes.
          false_positive_uv: optional [J, 2] candidate false-positive skeleton (px).
          false_positive_visible: optional [J] bool for the candidate.
          joint_layout: the layout of the J joints (a ``LIMB_GROUPS`` key); J must be
            its joint count.

        Returns:
          (joints_uv [P', J, 2], visible [P', J], amplitude [P', J]) with P' = P or
          P + 1 when a false positive was added (it is the last row).
        """
        uv, vis = np.asarray(joints_uv, np.float64), np.asarray(visible, bool)
        amp = np.asarray(amplitude, np.float64)
        if uv.ndim != 3 or uv.shape[-1] != 2 or vis.shape != uv.shape[:2] or \
                amp.shape != uv.shape[:2]:
            raise DetectorNoiseError(f"DetectorNoise.apply: expected joints_uv [P, J, 2], "
                                     f"visible and amplitude [P, J]; got {uv.shape}, "
                                     f"{vis.shape}, {amp.shape}")
        if joint_layout not in LIMB_GROUPS:
            raise DetectorNoiseError(f"DetectorNoise.apply: joint_layout must be one of "
                                     f"{sorted(LIMB_GROUPS)}, got {joint_layout!r}")
        if uv.shape[1] != JOINT_LAYOUTS[joint_layout]:
            raise DetectorNoiseError(f"DetectorNoise.apply: joint_layout {joint_layout!r} has "
                                     f"{JOINT_LAYOUTS[joint_layout]} joints, got joints_uv "
                                     f"{uv.shape}")
        groups = LIMB_GROUPS[joint_layout]
        if self.limb_swap_prob > 0:
            uv, vis, amp = swap_limbs(rng, uv, vis, amp, self.limb_swap_prob,
                                      arm_pairs=groups.arm_pairs, leg_pairs=groups.leg_pairs)
        if self.jitter_std_px > 0:
            uv = jitter_joints(rng, uv, self.jitter_std_px)
        if self.missed_joint_prob > 0:
            vis = drop_joints(rng, vis, self.missed_joint_prob)
        if self.partial_person_prob > 0:
            vis = truncate_people(rng, vis, self.partial_person_prob,
                                  lower_legs=groups.lower_legs, lower_body=groups.lower_body)
        if self.false_positive_prob > 0 and false_positive_uv is not None:
            uv, vis, amp = add_false_positive(
                rng, uv, vis, amp, false_positive_uv, false_positive_visible,
                self.false_positive_prob, self.false_positive_amplitude)
        return uv, vis, amp


def jitter_joints(rng: np.random.Generator, joints_uv, std_px: float) -> np.ndarray:
    """[..., 2] joints + N(0, std_px^2) per coordinate (original px)."""
    uv = np.asarray(joints_uv, np.float64)
    return uv + std_px * rng.standard_normal(uv.shape)


def drop_joints(rng: np.random.Generator, visible, prob: float) -> np.ndarray:
    """[P, J] visibility with each joint independently missed with probability ``prob``."""
    vis = np.asarray(visible, bool)
    return vis & (rng.random(vis.shape) >= prob)


def swap_limbs(rng: np.random.Generator, joints_uv, visible, amplitude, prob: float, *,
               arm_pairs=ARM_PAIRS, leg_pairs=LEG_PAIRS):
    """With probability ``prob`` per person, swaps left/right of one arm or leg.

    The limb (arm: elbows+wrists, leg: knees+ankles) is chosen uniformly. Positions,
    visibility and amplitude move together (the detector labels the wrong side).
    ``arm_pairs`` / ``leg_pairs``: the (left, right) joint ids of the layout
    (``LIMB_GROUPS[layout]``; default COCO-17).

    Returns:
      (joints_uv [P, J, 2], visible [P, J], amplitude [P, J]) copies, and nothing else
      changes.
    """
    uv, vis, amp = (np.array(a) for a in (joints_uv, visible, amplitude))
    num_people = uv.shape[0]
    swap = rng.random(num_people) < prob
    use_leg = rng.random(num_people) < 0.5
    for p in np.flatnonzero(swap):
        for left, right in (leg_pairs if use_leg[p] else arm_pairs):
            for a in (uv, vis, amp):
                a[p, [left, right]] = a[p, [right, left]]
    return uv, vis, amp


def truncate_people(rng: np.random.Generator, visible, prob: float, *,
                    lower_legs=LOWER_LEGS, lower_body=LOWER_BODY) -> np.ndarray:
    """With probability ``prob`` per person, hides the lower legs or the lower body.

    ``lower_legs`` / ``lower_body``: the joint ids of the layout (``LIMB_GROUPS[layout]``;
    default COCO-17).

    Returns:
      [P, J] visibility: knees+ankles (half the cases) or hips+knees+ankles hidden.
    """
    vis = np.array(visible, bool)
    num_people = vis.shape[0]
    hit = rng.random(num_people) < prob
    whole_lower = rng.random(num_people) < 0.5
    for p in np.flatnonzero(hit):
        vis[p, list(lower_body if whole_lower[p] else lower_legs)] = False
    return vis


def add_false_positive(rng: np.random.Generator, joints_uv, visible, amplitude, candidate_uv,
                       candidate_visible, prob: float, amplitude_range=(0.2, 0.5)):
    """With probability ``prob`` appends the candidate skeleton as a low-amplitude person.

    Args:
      rng: generator.
      joints_uv, visible, amplitude: [P, J, 2], [P, J], [P, J].
      candidate_uv: [J, 2] a plausible 2D skeleton (original px).
      candidate_visible: [J] bool (None: all visible).
      prob: probability of adding it.
      amplitude_range: (lo, hi) its per-joint amplitude, uniform.

    Returns:
      (joints_uv, visible, amplitude), one row longer if it was added.
    """
    cand = np.asarray(candidate_uv, np.float64)
    num_joints = np.shape(visible)[1]
    if cand.shape != (num_joints, 2):
        raise DetectorNoiseError(f"add_false_positive: candidate_uv must be [{num_joints}, 2], "
                                 f"got {cand.shape}")
    cand_vis = np.ones(num_joints, bool) if candidate_visible is None else \
        np.asarray(candidate_visible, bool)
    add = rng.random() < prob
    amp = rng.uniform(amplitude_range[0], amplitude_range[1], num_joints)
    if not add or not cand_vis.any():
        return joints_uv, visible, amplitude
    return (np.concatenate([joints_uv, cand[None]]), np.concatenate([visible, cand_vis[None]]),
            np.concatenate([amplitude, amp[None]]))
