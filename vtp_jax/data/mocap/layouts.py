"""Skeleton layouts of the mocap sources and their mapping to COCO-17.

COCO-17 order: 0 nose, 1 left eye, 2 right eye, 3 left ear, 4 right ear, 5/6 left/right
shoulder, 7/8 elbow, 9/10 wrist, 11/12 hip, 13/14 knee, 15/16 ankle. COCO "left" is the
person's own left; every layout below names the person's own left side ``L``/``Left``/``l`` (checked
on walking clips in tests/data/test_pose_sources.py: the left hip lies on the left of the
walking direction).

Each ``Layout`` maps the 12 body joints (COCO 5..16) to joint names of the rig, plus two joints
for the head: ``head`` (the rig's head joint, at about ear level, where the skull sits on the
neck) and ``neck`` (a joint below it; ``neck -> head`` gives the head's up direction). Mocap
rigs have no face markers, so the five face keypoints come from ``face_keypoints``:

  * up ``u`` = unit(head - neck);
  * the body's left ``l0`` = unit(L shoulder - R shoulder) + unit(L hip - R hip) (shoulders and
    hips together are robust to a twisted trunk); forward ``f`` = unit(l0 x u); left
    ``l`` = u x f, so (l, u, f) is a right-handed frame whatever the world axes are;
  * keypoint = head + a * f + b * u + c * l with (a, b, c) in mm from ``FACE_OFFSETS_MM``,
    adult head proportions expressed about the skull's pivot on the neck: eyes 80 mm forward,
    45 mm up, 32 mm to each side (half the interpupillary distance); ears on the pivot's
    vertical, 25 mm up, 72 mm to each side (half the head breadth); nose tip 100 mm forward,
    10 mm up. ``u`` follows the (forward-leaning) neck, which is why "up" offsets are larger
    than in an upright head frame; the iClone rig's own eye joints sit about 85 mm forward and
    70 mm up in this frame (tests/data/test_pose_sources.py checks the rule against them).
    The head top is taken as ``HEAD_TOP_ABOVE_HEAD_MM`` = 120 mm above the head joint along
    ``u`` (CMU's ASF head bone is ~100 mm; Bandai-Namco's README says ~0.1 m), i.e. about
    110 mm above the nose.
Head yaw relative to the trunk is not modelled: mocap head joints are rig-specific and
BVH End Sites of the head often have zero length, so the body's facing direction is the one
quantity available in every source.
"""

import dataclasses

import numpy as np


COCO17_NAMES = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle")
BODY_COCO_IDS = tuple(range(5, 17))

CMU_LICENCE = ("CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu, NSF EIA-0196217): "
               "free for research and commercial use, do not resell the data")
BANDAI_LICENCE = ("CC BY-NC 4.0: Bandai-Namco-Research-Motiondataset (arXiv:2306.08861)")
PANOPTIC_LICENCE = ("CMU Panoptic Studio dataset terms (domedb.perception.cs.cmu.edu): "
                    "non-commercial research use")

# (forward, up, left) offsets from the head joint in mm, COCO ids 0..4.
FACE_OFFSETS_MM = np.array([
    [100.0, 10.0, 0.0],    # nose tip
    [80.0, 45.0, 32.0],    # left eye
    [80.0, 45.0, -32.0],   # right eye
    [0.0, 25.0, 72.0],     # left ear
    [0.0, 25.0, -72.0],    # right ear
])
HEAD_TOP_ABOVE_HEAD_MM = 120.0


@dataclasses.dataclass(frozen=True)
class Layout:
    """One rig: ``body`` names for COCO 5..16, ``head``/``neck`` names, default metres per
    file unit (None: read from the file, ASF) and the licence."""

    name: str
    body: tuple[str, ...]
    head: str
    neck: str
    metres_per_unit: float | None
    licence: str

    def table(self) -> dict:
        """COCO-17 name -> rig joint name (face keypoints -> ``"derived from <head>"``)."""
        face = {n: f"derived from {self.head}" for n in COCO17_NAMES[:5]}
        return dict(face, **dict(zip(COCO17_NAMES[5:], self.body)))

    @property
    def required(self) -> tuple[str, ...]:
        return self.body + (self.head, self.neck)


def _body(sho, elb, wri, hip, knee, ank, left, right):
    """The 12 names for COCO 5..16 from ``str.format`` templates with {s} = side token."""
    names = []
    for template in (sho, elb, wri, hip, knee, ank):
        names += [template.format(s=left), template.format(s=right)]
    return tuple(names)


# CMU ASF (bone END points; upperneck's end is where the head bone starts).
CMU_ASF = Layout(
    "cmu_asf", _body("{s}clavicle", "{s}humerus", "{s}radius", "{s}hipjoint", "{s}femur",
                     "{s}tibia", "l", "r"),
    head="upperneck", neck="lowerneck", metres_per_unit=None, licence=CMU_LICENCE)
# The cgspeed BVH conversion of CMU (joint = start of the ASF bone of the same role).
CMU_CGSPEED_BVH = Layout(
    "cmu_cgspeed_bvh", _body("{s}Arm", "{s}ForeArm", "{s}Hand", "{s}UpLeg", "{s}Leg",
                             "{s}Foot", "Left", "Right"),
    head="Head", neck="Neck1", metres_per_unit=0.0254 / 0.45, licence=CMU_LICENCE)
# CMU BVH scaled to metres (subject 131 files).
CMU_SCALED_BVH = Layout(
    "cmu_scaled_bvh", _body("{s}Shoulder", "{s}Elbow", "{s}Wrist", "{s}Hip", "{s}Knee",
                            "{s}Ankle", "Left", "Right"),
    head="Head", neck="Neck", metres_per_unit=1.0, licence=CMU_LICENCE)
# CMU retargeted to the 100-joint iClone / Character Creator rig (cm).
ICLONE_RIG = Layout(
    "iclone_rig", _body("CC_Base_{s}_Upperarm", "CC_Base_{s}_Forearm", "CC_Base_{s}_Hand",
                        "CC_Base_{s}_Thigh", "CC_Base_{s}_Calf", "CC_Base_{s}_Foot", "L", "R"),
    head="CC_Base_Head", neck="CC_Base_NeckTwist01", metres_per_unit=0.01, licence=CMU_LICENCE)
# Bandai-Namco-Research-Motiondataset 22-joint skeleton (cm).
BANDAI_NAMCO = Layout(
    "bandai_namco", _body("UpperArm_{s}", "LowerArm_{s}", "Hand_{s}", "UpperLeg_{s}",
                          "LowerLeg_{s}", "Foot_{s}", "L", "R"),
    head="Head", neck="Neck", metres_per_unit=0.01, licence=BANDAI_LICENCE)

BVH_LAYOUTS = {layout.name: layout for layout in
               (CMU_CGSPEED_BVH, CMU_SCALED_BVH, ICLONE_RIG, BANDAI_NAMCO)}
LAYOUTS = dict(BVH_LAYOUTS, cmu_asf=CMU_ASF)


class LayoutError(ValueError):
    """No (or more than one) known layout fits a skeleton's joint names."""


def detect_layout(names, source: str = "<skeleton>") -> Layout:
    """The BVH layout whose required joint names all occur in ``names``.

    Raises:
      LayoutError: naming ``source`` when no layout, or more than one, fits.
    """
    present = set(names)
    fits = [layout for layout in BVH_LAYOUTS.values() if set(layout.required) <= present]
    if len(fits) != 1:
        closest = min(BVH_LAYOUTS.values(), key=lambda lay: len(set(lay.required) - present))
        missing = sorted(set(closest.required) - present)
        what = ("several layouts fit: " + ", ".join(f.name for f in fits) if fits else
                f"no known layout fits (closest {closest.name!r} lacks {missing})")
        raise LayoutError(f"{source}: {what}; pass layout= explicitly")
    return fits[0]


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-9)


def face_keypoints(head, neck, l_sho, r_sho, l_hip, r_hip) -> np.ndarray:
    """The five COCO face keypoints from the head joint and the body's facing direction.

    Args:
      head, neck, l_sho, r_sho, l_hip, r_hip: [F, 3] joint positions in mm in any right-handed
        frame.

    Returns:
      [F, 5, 3] nose, left eye, right eye, left ear, right ear in mm (rule in module docstring).
    """
    up = _unit(head - neck)  # [F, 3]
    left0 = _unit(l_sho - r_sho) + _unit(l_hip - r_hip)
    fwd = _unit(np.cross(left0, up))
    left = np.cross(up, fwd)
    basis = np.stack([fwd, up, left], axis=1)  # [F, 3 (f, u, l), 3 (xyz)]
    return head[:, None, :] + np.einsum("kb,fbd->fkd", FACE_OFFSETS_MM, basis)  # [F, 5, 3]


def coco17_from_joints(joints: dict, layout: Layout) -> np.ndarray:
    """COCO-17 poses from a rig's joint positions.

    Args:
      joints: name -> [F, 3] positions in mm (right-handed frame), containing
        ``layout.required``.
      layout: the rig.

    Returns:
      [F, 17, 3] COCO-17 joints in mm.
    """
    body = np.stack([joints[n] for n in layout.body], axis=1)  # [F, 12, 3]
    face = face_keypoints(joints[layout.head], joints[layout.neck], body[:, 0], body[:, 1],
                          body[:, 6], body[:, 7])  # [F, 5, 3]
    return np.concatenate([face, body], axis=1)  # [F, 17, 3]
