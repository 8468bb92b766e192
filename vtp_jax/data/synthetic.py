"""Synthetic multi-person training scenes, a pure function of (seed, index).

Follows the VoxelPose/VTP ``shelf_synthetic.py`` / ``campus_synthetic.py`` protocol
(PROTOCOLS.md 4), with every generator draw from ``np.random.default_rng((seed,
index))`` so any sample can be rebuilt alone:

1. Draw the number of people uniformly in ``SceneConfig.num_people`` and that many
   bank poses with replacement; optionally reshape each (``SceneConfig.body_shape``,
   ``vtp_jax.data.body_shape``: torso, leg and height scales; not in the reference).
2. Per person: a rotation theta ~ U(-180, 180) deg about the vertical axis through
   its mid-hip (COCO 11, 12; z kept), and a new mid-hip position: uniform in the
   config box with p = 0.7 (always for the first person), otherwise a random
   placed centre + N(500, 50) mm per axis with a random sign per axis.
3. Validity: IoU < 0.01 of the ground-plane bbox of the visible joints with every
   placed bbox; optionally (Campus; a switch for all presets) the point
   (centre_xy, 1000 mm) projects with a 10 px margin into >= 2 views; optionally
   (Faster VoxelPose) all visible joints lie inside the capture space. Up to 100
   centres (same rotation); on failure the scene stops at the people placed so
   far (with the ``break`` the reference lacks).
4. Joint layout (``joint_layout``): "coco17" keeps the bank's joints; "panoptic15"
   converts the placed people to the 15 Panoptic joints
   (``skeletons.panoptic15_from_coco17``). Placement above always works on COCO-17.
5. Per view: project, 2D visibility = 3D vis AND in front AND inside the image
   (0 <= u <= W - 1, 0 <= v <= H - 1) AND inside the letterboxed input image;
   amplitude augmentation and person dropout of the preset; optional
   ``DetectorNoise`` (limb ids of the layout; false positives converted too); render
   the J input heatmaps (17 or 15).
6. Targets: roots (COCO-17: mid-hip; Panoptic-15: joint 2, the body centre, as
   ``evaluation.evaluate_panoptic`` uses), the CPN root target on the capture grid,
   padding to P_max with masks.

Sample schema (a dict of numpy arrays; the cameras are a dataset constant):
  heatmaps     [V, J, H, W] float32  input heatmaps in [0, 1].
  roots_mm     [P, 3] float32        roots of the layout, world mm (0 in padded slots).
  joints_mm    [P, J, 3] float32     joints of the layout, world mm (0 in padded slots).
  joints_vis   [P, J] bool           3D visibility from the bank (loss weights).
  person_valid [P] bool              real people (the first ``num_people`` slots).
  cpn_target   [X, Y, Z] float32     CPN root target on the capture grid.

Deviations from the reference (documented in the functions): the ground IoU uses
max(0, dx) * max(0, dy) (the reference's max(0, dx * dy) counts two negative
overlaps as an intersection), and Gaussians are centred exactly on the integer
pixel (the reference's window arithmetic shifts some peaks by -1 px).

Note: V views, P people (padded to P_max), J joints, H W heatmap, X Y Z voxels.
"""

import dataclasses

import numpy as np

from vtp_jax import skeletons
from vtp_jax.data import heatmaps as hm
from vtp_jax.data import rigs
from vtp_jax.data.body_shape import BodyShape
from vtp_jax.data.detector_noise import DetectorNoise
from vtp_jax.data.pose_bank import PoseBank
from vtp_jax.geometry.cameras import Camera
from vtp_jax.geometry.voxels import VoxelGrid


ROOT_JOINTS = skeletons.COCO17_HIPS  # the root is their mean
JOINT_LAYOUTS = tuple(skeletons.JOINT_LAYOUTS)
# Panoptic-15 amplitudes are drawn as COCO-17 ones and gathered from these COCO ids:
# shared joints keep their COCO rule; neck and body centre take the independent draws
# of the eyes (1, 2), which get the "other" rule in every variant, as joints that are
# not elbows, wrists, knees or ankles should.
_PANOPTIC15_AMPLITUDE_FROM_COCO17 = tuple(
    c if c >= 0 else {0: 1, 2: 2}[j] for j, c in enumerate(skeletons.PANOPTIC15_FROM_COCO17))


class SyntheticError(ValueError):
    """Bad synthetic-scene configuration or inputs."""


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """How people are placed in a synthetic scene and how their heatmaps are augmented.

    Attributes:
      name: preset name.
      num_people: (lo, hi) inclusive uniform range of people per scene.
      box_x_mm, box_y_mm: (lo, hi) range of uniformly drawn mid-hip centres, mm.
      uniform_prob: probability of a uniform centre (else near an existing one).
      neighbour_offset_mm: (mean, std) of the per-axis offset to a neighbour, mm.
      max_iou: ground-plane bbox IoU limit between people.
      min_views: >0: the point (centre_xy, ``centre_height_mm``) must project inside
        this many views with ``view_margin_px`` (Campus: 2); 0 = off.
      view_margin_px: margin for ``min_views`` (strict: margin < u < W - margin).
      centre_height_mm: height of the checked point, mm.
      require_inside_space: all visible joints inside the capture space (Faster
        VoxelPose's check).
      inside_space_axes: the axes that check applies to: 3 (x, y, z: the reference) or
        2 (x, y only). The generic preset uses 2: the capture space is often only 2 m
        high (Panoptic: z up to 1.8 m) and a person with raised hands above it is still
        a person the CPN (root inside) and the 2 m head cube (around the root) handle;
        with 3, such poses were rejected and a scene whose first person failed was empty.
      max_tries: centres tried per person before the scene is truncated.
      amplitude_variant: "shelf", "campus" or None (no amplitude augmentation).
      person_dropout: probability of leaving a person out of one view's heatmaps.
      body_shape: optional per-person reshaping of the bank poses before placement
        (``vtp_jax.data.body_shape``; None = the reference's unchanged poses).
    """

    name: str
    num_people: tuple[int, int]
    box_x_mm: tuple[float, float]
    box_y_mm: tuple[float, float]
    uniform_prob: float = 0.7
    neighbour_offset_mm: tuple[float, float] = (500.0, 50.0)
    max_iou: float = 0.01
    min_views: int = 0
    view_margin_px: float = 10.0
    centre_height_mm: float = 1000.0
    require_inside_space: bool = False
    inside_space_axes: int = 3
    max_tries: int = 100
    amplitude_variant: str | None = "shelf"
    person_dropout: float = 0.0
    body_shape: BodyShape | None = None

    def __post_init__(self):
        lo, hi = self.num_people
        if not 1 <= lo <= hi:
            raise SyntheticError(f"SceneConfig.num_people: expected 1 <= lo <= hi, got "
                                 f"{self.num_people}")
        for name in ("box_x_mm", "box_y_mm"):
            a, b = getattr(self, name)
            if not a < b:
                raise SyntheticError(f"SceneConfig.{name}: expected lo < hi mm, got {(a, b)}")
        if self.amplitude_variant not in (None,) + hm.AMPLITUDE_VARIANTS:
            raise SyntheticError(f"SceneConfig.amplitude_variant: expected None or one of "
                                 f"{hm.AMPLITUDE_VARIANTS}, got {self.amplitude_variant!r}")
        for name in ("uniform_prob", "person_dropout"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SyntheticError(f"SceneConfig.{name}: expected a probability, got "
                                     f"{getattr(self, name)}")
        if self.inside_space_axes not in (2, 3):
            raise SyntheticError(f"SceneConfig.inside_space_axes: expected 2 (x, y) or 3 "
                                 f"(x, y, z), got {self.inside_space_axes}")
        if self.max_tries < 1 or self.min_views < 0:
            raise SyntheticError(f"SceneConfig: max_tries >= 1 and min_views >= 0 expected, "
                                 f"got {self.max_tries}, {self.min_views}")


SHELF_SCENE = SceneConfig("shelf", (1, 5), (-1000.0, 2000.0), (-1600.0, 1600.0),
                          amplitude_variant="shelf", person_dropout=hm.SHELF_PERSON_DROPOUT)
CAMPUS_SCENE = SceneConfig("campus", (1, 9), (-2500.0, 8500.0), (-1000.0, 10000.0),
                           min_views=2, amplitude_variant="campus", person_dropout=0.0)


def generic_scene_config(cameras: Camera | None = None, space: VoxelGrid | None = None, *,
                         num_people=(1, 5), margin_mm: float = 500.0,
                         **overrides) -> SceneConfig:
    """A preset for any rig: the box is the capture space shrunk by ``margin_mm``.

    Args:
      cameras: the rig (used for ``rigs.space_for_rig`` when ``space`` is None).
      space: the capture grid; default ``space_for_rig(cameras)``.
      num_people: (lo, hi) people per scene.
      margin_mm: distance kept between drawn centres and the space's xy border.
      **overrides: other ``SceneConfig`` fields.

    Returns:
      ``SceneConfig`` with the >= 2 views and inside-space checks on and Shelf's
      amplitude augmentation and person dropout.
    """
    if space is None:
        if cameras is None:
            raise SyntheticError("generic_scene_config: give cameras or space")
        space = rigs.space_for_rig(cameras)
    bounds = []
    for a in range(2):
        lo = space.center_mm[a] - space.size_mm[a] / 2 + margin_mm
        hi = space.center_mm[a] + space.size_mm[a] / 2 - margin_mm
        if not lo < hi:
            raise SyntheticError(f"generic_scene_config: space {space} is smaller than twice "
                                 f"margin_mm={margin_mm}")
        bounds.append((lo, hi))
    fields = dict(name="generic", num_people=tuple(num_people), box_x_mm=bounds[0],
                  box_y_mm=bounds[1], min_views=2, require_inside_space=True,
                  inside_space_axes=2, amplitude_variant="shelf", person_dropout=hm.SHELF_PERSON_DROPOUT)
    fields.update(overrides)
    return SceneConfig(**fields)


def check_joint_layout(joint_layout: str, where: str) -> None:
    """Raises ``SyntheticError`` unless ``joint_layout`` is one of ``JOINT_LAYOUTS``."""
    if joint_layout not in JOINT_LAYOUTS:
        raise SyntheticError(f"{where}: joint_layout must be one of {JOINT_LAYOUTS}, got "
                             f"{joint_layout!r}")


def convert_layout(joints_mm, joints_vis, joint_layout: str):
    """COCO-17 people [n, 17, 3], [n, 17] -> the layout's [n, J, 3], [n, J].

    "coco17" returns the inputs unchanged; "panoptic15" applies
    ``skeletons.panoptic15_from_coco17``.
    """
    check_joint_layout(joint_layout, "convert_layout")
    if joint_layout == "coco17":
        return joints_mm, joints_vis
    return skeletons.panoptic15_from_coco17(joints_mm, joints_vis)


def layout_roots(joints_mm, joint_layout: str) -> np.ndarray:
    """[n, 3] roots of people [n, J, 3] in ``joint_layout``: the COCO mid-hip, or the
    Panoptic body centre (joint ``skeletons.PANOPTIC15_ROOT``)."""
    check_joint_layout(joint_layout, "layout_roots")
    joints = np.asarray(joints_mm)
    if joint_layout == "panoptic15":
        return joints[:, skeletons.PANOPTIC15_ROOT]
    return joints[:, list(ROOT_JOINTS)].mean(axis=1)


def _sample_amplitudes(rng, num_people, variant, num_joints, joint_layout):
    if joint_layout == "panoptic15":
        coco = hm.sample_amplitudes(rng, num_people, variant, skeletons.NUM_COCO_JOINTS)
        return coco[:, list(_PANOPTIC15_AMPLITUDE_FROM_COCO17)]  # [n, 15]
    return hm.sample_amplitudes(rng, num_people, variant, num_joints)


def _ground_bbox(xy, vis):
    """[4] (x0, y0, x1, y1) of the visible joints (all joints if none is visible)."""
    pts = xy[vis] if vis.any() else xy
    return np.concatenate([pts.min(axis=0), pts.max(axis=0)])


def ground_iou(box, boxes) -> np.ndarray:
    """IoU of one ground bbox [4] with boxes [N, 4] (x0, y0, x1, y1), mm.

    Unlike the reference (``max(0, dx * dy)``), disjoint boxes always get 0.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    dx = np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0])
    dy = np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1])
    inter = np.maximum(dx, 0.0) * np.maximum(dy, 0.0)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def views_seeing(cameras: Camera, points_mm, margin_px: float) -> np.ndarray:
    """[...] number of views where points [..., 3] project strictly inside the margin."""
    uv, in_front = rigs.project_points_np(cameras, points_mm)  # [V, ..., 2], [V, ...]
    wh = np.asarray(cameras.image_wh, np.float64).reshape(-1, 2)
    wh = wh.reshape((wh.shape[0],) + (1,) * (uv.ndim - 2) + (2,))
    inside = np.all((uv > margin_px) & (uv < wh - margin_px), axis=-1)
    return (inside & in_front).sum(axis=0)


def _space_bounds(grid: VoxelGrid):
    c, s = np.asarray(grid.center_mm), np.asarray(grid.size_mm)
    return c - s / 2, c + s / 2


def _new_centre(rng, centres, config):
    if not centres or rng.random() < config.uniform_prob:
        return np.array([rng.uniform(*config.box_x_mm), rng.uniform(*config.box_y_mm)])
    base = centres[rng.integers(len(centres))]
    mean, std = config.neighbour_offset_mm
    return base + rng.normal(mean, std, 2) * rng.choice([-1.0, 1.0], 2)


def _rotate_xy(xy, angle_rad):
    # Written out rather than ``xy @ R``: a BLAS product may round differently in a worker
    # process than in the parent, and batches must not depend on where they were made.
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)  # [x, y] -> [cx - sy, sx + cy]


def sample_scene(rng: np.random.Generator, bank: PoseBank, cameras: Camera,
                 config: SceneConfig, capture_grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """Places people from the bank into one scene (steps 1-3 of the module docstring).

    Args:
      rng: the sample's generator.
      bank: 3D pose source (COCO-17, mm, z up).
      cameras: V-stacked ``Camera`` (for the ``min_views`` rule).
      config: placement rules.
      capture_grid: the CPN space (for ``require_inside_space``).

    Returns:
      joints_mm [n, J, 3] float64 and joints_vis [n, J] bool, 1 <= n <= num_people[1]
      (n < the drawn count only when a person could not be placed).

    References: VoxelPose ``shelf_synthetic.py`` / ``campus_synthetic.py``
    ``__getitem__``, ``get_new_center``, ``isvalid`` (PROTOCOLS.md 4).
    """
    if len(bank) == 0:
        raise SyntheticError("sample_scene: the pose bank is empty")
    lo, hi = config.num_people
    count = int(rng.integers(lo, hi + 1))
    chosen = rng.integers(0, len(bank), count)  # with replacement, like np.random.choice
    joints = bank.poses_mm[chosen].astype(np.float64)  # [n, J, 3]
    vis = bank.vis[chosen].copy()  # [n, J]
    if config.body_shape is not None:
        joints = config.body_shape.apply(rng, joints)
    space_lo, space_hi = _space_bounds(capture_grid)
    boxes, centres = [], []
    placed = 0
    for i in range(count):
        xy = joints[i, :, :2]
        centre = xy[list(ROOT_JOINTS)].mean(axis=0)
        rotated = _rotate_xy(xy - centre, rng.uniform(-np.pi, np.pi))  # [J, 2] about mid-hip
        for _ in range(config.max_tries):
            new_centre = _new_centre(rng, centres, config)
            new_xy = rotated + new_centre
            box = _ground_bbox(new_xy, vis[i])
            ok = not boxes or ground_iou(box, np.stack(boxes)).max() < config.max_iou
            if ok and config.min_views > 0:
                point = np.array([new_centre[0], new_centre[1], config.centre_height_mm])
                ok = views_seeing(cameras, point, config.view_margin_px) >= config.min_views
            if ok and config.require_inside_space:
                pts = np.concatenate([new_xy, joints[i, :, 2:]], -1)[vis[i]]
                k = config.inside_space_axes
                ok = bool(np.all((pts[:, :k] >= space_lo[:k]) & (pts[:, :k] <= space_hi[:k])))
            if ok:
                break
        else:
            break  # the reference truncates here but forgets to stop the loop
        joints[i, :, :2] = new_xy
        boxes.append(box)
        centres.append(new_centre)
        placed += 1
    return joints[:placed], vis[:placed]


def visibility_2d(cameras: Camera, uv, in_front, input_wh) -> np.ndarray:
    """[V, ...] bool: in front, inside the original image and inside the input image.

    Args:
      cameras: V-stacked ``Camera``.
      uv: [V, ..., 2] original-image px; in_front: [V, ...] bool.
      input_wh: (W_in, H_in) network input px.

    References: PROTOCOLS.md 4 "Per view".
    """
    inside = rigs.inside_image_np(cameras, uv)
    wh = np.asarray(cameras.image_wh, np.float64).reshape(-1, 2)
    inside_input = np.zeros_like(inside)
    for v in range(wh.shape[0]):
        uv_in = hm.image_to_input_np(uv[v], wh[v], input_wh)
        inside_input[v] = np.all(uv_in >= 0, axis=-1) & (uv_in[..., 0] < input_wh[0]) & \
            (uv_in[..., 1] < input_wh[1])
    return in_front & inside & inside_input


def _false_positive_candidate(rng, bank, cameras, view, config, joint_layout="coco17"):
    """[J, 2] px and [J] bool: a random bank pose at a random place, seen by one view,
    in ``joint_layout`` (placed as COCO-17, then converted)."""
    pose = bank.poses_mm[rng.integers(len(bank))].astype(np.float64)  # [17, 3]
    centre = pose[list(ROOT_JOINTS), :2].mean(axis=0)
    pose[:, :2] = _rotate_xy(pose[:, :2] - centre, rng.uniform(-np.pi, np.pi)) + \
        np.array([rng.uniform(*config.box_x_mm), rng.uniform(*config.box_y_mm)])
    # As for COCO-17, the candidate's own 3D visibility is not used (only the view's).
    pose, _ = convert_layout(pose, np.ones(pose.shape[0], bool), joint_layout)  # [J, 3]
    one = dataclasses.replace(cameras, **{f.name: np.asarray(getattr(cameras, f.name))[view]
                                          for f in dataclasses.fields(cameras)})
    uv, in_front = rigs.project_points_np(one, pose)  # [1, J, 2], [1, J]
    return uv[0], (in_front & rigs.inside_image_np(one, uv))[0]


def render_views(rng: np.random.Generator, joints_mm, joints_vis, cameras: Camera,
                 config: SceneConfig, input_wh, heatmap_wh, noise: DetectorNoise | None = None,
                 bank: PoseBank | None = None, *, joint_layout: str = "coco17") -> np.ndarray:
    """Step 5: the [V, J, H, W] float32 input heatmaps of one scene.

    Args:
      rng: the sample's generator.
      joints_mm: [n, J, 3] world mm; joints_vis: [n, J] bool 3D visibility.
      cameras: V-stacked ``Camera``.
      config: amplitude variant and person dropout.
      input_wh: (W_in, H_in) network input px; heatmap_wh: (W_hm, H_hm) px.
      noise: optional detector noise (false positives need ``bank``).
      bank: pose source of false-positive skeletons (COCO-17, converted to the layout).
      joint_layout: the layout of ``joints_mm``, for the amplitude groups, the noise's
        limb ids and the false positives ("panoptic15" needs J = 15; "coco17" leaves J
        free when no noise is applied, e.g. for GT of another layout without
        augmentation).
    """
    check_joint_layout(joint_layout, "render_views")
    joints = np.asarray(joints_mm, np.float64)
    num_people, num_joints = joints.shape[:2]
    if joint_layout == "panoptic15" and num_joints != skeletons.NUM_PANOPTIC15_JOINTS:
        raise SyntheticError(f"render_views: joint_layout 'panoptic15' expects joints_mm "
                             f"[n, 15, 3], got {joints.shape}")
    uv, in_front = rigs.project_points_np(cameras, joints)  # [V, n, J, 2], [V, n, J]
    vis2d = visibility_2d(cameras, uv, in_front, input_wh) & np.asarray(joints_vis, bool)[None]
    wh = np.asarray(cameras.image_wh, np.float64).reshape(-1, 2)
    num_views = wh.shape[0]
    out = np.zeros((num_views, num_joints, heatmap_wh[1], heatmap_wh[0]), np.float32)
    for v in range(num_views):
        if config.amplitude_variant is None:
            amplitude = np.ones((num_people, num_joints))
        else:
            amplitude = _sample_amplitudes(rng, num_people, config.amplitude_variant,
                                           num_joints, joint_layout)
        vis = vis2d[v]
        if config.person_dropout > 0:
            vis = vis & hm.sample_person_keep(rng, num_people, config.person_dropout)[:, None]
        uv_v = uv[v]
        if noise is not None:
            fp_uv = fp_vis = None
            if noise.false_positive_prob > 0 and bank is not None:
                fp_uv, fp_vis = _false_positive_candidate(rng, bank, cameras, v, config,
                                                          joint_layout)
            uv_v, vis, amplitude = noise.apply(rng, uv_v, vis, amplitude, fp_uv, fp_vis,
                                               joint_layout=joint_layout)
        uv_hm = hm.image_to_heatmap_np(uv_v, wh[v], input_wh, heatmap_wh)
        hm.render_heatmaps(uv_hm, vis, amplitude, heatmap_wh, out=out[v])
    return out


def pad_people(joints_mm, joints_vis, max_people: int,
               joint_layout: str = "coco17") -> dict[str, np.ndarray]:
    """Pads n people to ``max_people`` slots: joints_mm, joints_vis, roots_mm (the
    layout's root, ``layout_roots``), person_valid."""
    joints = np.asarray(joints_mm, np.float64)
    n, num_joints = joints.shape[:2]
    if n > max_people:
        raise SyntheticError(f"pad_people: {n} people do not fit max_people={max_people}")
    out_joints = np.zeros((max_people, num_joints, 3), np.float32)
    out_joints[:n] = joints
    out_vis = np.zeros((max_people, num_joints), bool)
    out_vis[:n] = joints_vis
    roots = np.zeros((max_people, 3), np.float32)
    roots[:n] = layout_roots(joints, joint_layout)
    valid = np.arange(max_people) < n
    return dict(roots_mm=roots, joints_mm=out_joints, joints_vis=out_vis, person_valid=valid)


def synthetic_sample(seed: int, index: int, *, bank: PoseBank, cameras: Camera,
                     config: SceneConfig, capture_grid: VoxelGrid, input_wh, heatmap_wh,
                     max_people: int, noise: DetectorNoise | None = None,
                     joint_layout: str = "coco17") -> dict[str, np.ndarray]:
    """One training sample (schema in the module docstring), a pure function of (seed, index).

    Args:
      seed, index: non-negative ints; the generator is ``default_rng((seed, index))``.
      bank: 3D pose source.
      cameras: V-stacked ``Camera``.
      config: scene preset.
      capture_grid: CPN capture grid (target and inside-space check).
      input_wh: (W_in, H_in) network input px.
      heatmap_wh: (W_hm, H_hm) heatmap px.
      max_people: P_max >= config.num_people[1].
      noise: optional ``DetectorNoise``.
      joint_layout: "coco17" (the bank's joints) or "panoptic15" (converted after
        placement, before projection; root = body centre).

    References: PROTOCOLS.md 4 (scene), 1.5 (target).
    """
    check_joint_layout(joint_layout, "synthetic_sample")
    if max_people < config.num_people[1]:
        raise SyntheticError(f"synthetic_sample: max_people={max_people} is below the preset's "
                             f"{config.num_people[1]} people")
    rng = np.random.default_rng((int(seed), int(index)))
    joints, vis = sample_scene(rng, bank, cameras, config, capture_grid)  # COCO-17
    joints, vis = convert_layout(joints, vis, joint_layout)
    sample = pad_people(joints, vis, max_people, joint_layout)
    sample["heatmaps"] = render_views(rng, joints, vis, cameras, config, input_wh, heatmap_wh,
                                      noise, bank, joint_layout=joint_layout)
    sample["cpn_target"] = hm.root_target(sample["roots_mm"], sample["person_valid"],
                                          capture_grid)
    return sample
