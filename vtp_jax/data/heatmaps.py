"""Input-heatmap rendering from 2D joints and the CPN root target (numpy side).

The renderer reproduces VoxelPose's ``generate_input_heatmap`` (PROTOCOLS.md 4),
used both for synthetic training scenes and for real 2D detections at test time:

  * one Gaussian exp(-d^2 / (2 sigma^2)) per visible joint, peak ``amplitude``,
    centred on the integer heatmap pixel (int(u_hm), int(v_hm)) and evaluated in a
    square window of +-3 sigma pixels;
  * sigma is per person: sigma = 3 sqrt(2) clip(L, 48, 192) / 96 heatmap px, where L
    is the larger side of the bbox of the person's visible joints in heatmap px
    (sigma in [2.12, 8.49] px);
  * people are combined with a pixel-wise max, then the map is clipped to [0, 1].

Augmentations of the reference are separate seeded functions taking a
``np.random.Generator``: ``sample_amplitudes`` (Shelf and Campus variants) and
``sample_person_keep`` (Shelf's person dropout).

``root_target`` is the CPN training target of PROTOCOLS.md 1.5: a 3D Gaussian of
sigma 200 mm around each root on the capture grid, +-3 sigma window, max over
people, clipped to [0, 1].

Note: P people, J joints, H W heatmap rows/columns, X Y Z voxels.
"""

import functools
from collections.abc import Sequence

import numpy as np

from vtp_jax.geometry import transforms
from vtp_jax.geometry.voxels import VoxelGrid


# The reference's NETWORK.SIGMA and its person-size normalisation (heatmap px).
BASE_SIGMA = 3.0
SIZE_REFERENCE_PX = 96.0
SIZE_CLIP_PX = (48.0, 192.0)
# Gaussians are evaluated inside +-WINDOW_SIGMAS sigma only.
WINDOW_SIGMAS = 3.0
# Root target (CPN) sigma in mm.
ROOT_SIGMA_MM = 200.0

# Amplitude augmentation tables: (COCO joint ids, factor, probability). Joints not
# listed get the "other" rule. PROTOCOLS.md 4 "Amplitude augmentation".
_AMPLITUDE_RULES = {
    "shelf": (((7, 8, 13, 14), 0.5, 0.1), ((9, 10, 15, 16), 0.2, 0.1)),
    "campus": (((7, 8), 0.5, 0.1), ((9, 10), 0.2, 0.1)),
}
_OTHER_FACTOR, _OTHER_PROB = 0.5, 0.05
# Base jitter: 0.9 + N(0, 0.03) with probability 0.6, else 1.0.
_BASE_PROB, _BASE_MEAN, _BASE_STD = 0.6, 0.9, 0.03
# Shelf's person dropout: a person is left out of one view's heatmaps.
SHELF_PERSON_DROPOUT = 0.05

AMPLITUDE_VARIANTS = tuple(_AMPLITUDE_RULES)


class HeatmapError(ValueError):
    """Bad input to a heatmap renderer."""


def person_sigma_px(joints_uv_hm: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """The reference's size-dependent Gaussian sigma of each person.

    Args:
      joints_uv_hm: [P, J, 2] joint positions in heatmap px.
      visible: [P, J] bool, joints that count for the bbox.

    Returns:
      [P] float64 sigma in heatmap px, 3 sqrt(2) clip(L, 48, 192) / 96 with L the
      larger bbox side of the visible joints; 0 for people with no visible joint.
    """
    uv = np.asarray(joints_uv_hm, np.float64)
    vis = np.asarray(visible, bool)
    lo = np.where(vis[..., None], uv, np.inf).min(axis=1)  # [P, 2]
    hi = np.where(vis[..., None], uv, -np.inf).max(axis=1)  # [P, 2]
    any_vis = vis.any(axis=1)
    side = np.where(any_vis, (hi - lo).max(axis=1), 0.0)  # [P]; -inf where none visible
    sigma = BASE_SIGMA * np.sqrt(2.0) * np.clip(side, *SIZE_CLIP_PX) / SIZE_REFERENCE_PX
    return np.where(any_vis, sigma, 0.0)


def _check_people(joints_uv_hm, visible, amplitude, heatmap_wh):
    uv = np.asarray(joints_uv_hm, np.float64)
    if uv.ndim != 3 or uv.shape[-1] != 2:
        raise HeatmapError(f"render_heatmaps: joints_uv_hm must be [P, J, 2] heatmap px, "
                           f"got shape {uv.shape}")
    vis = np.asarray(visible, bool)
    if vis.shape != uv.shape[:2]:
        raise HeatmapError(f"render_heatmaps: visible must be [P, J] = {uv.shape[:2]}, "
                           f"got {vis.shape}")
    amp = np.ones(uv.shape[:2]) if amplitude is None else np.asarray(amplitude, np.float64)
    if amp.shape != uv.shape[:2]:
        raise HeatmapError(f"render_heatmaps: amplitude must be [P, J] = {uv.shape[:2]}, "
                           f"got {amp.shape}")
    wh = tuple(int(x) for x in heatmap_wh)
    if len(wh) != 2 or min(wh) < 1:
        raise HeatmapError(f"render_heatmaps: heatmap_wh must be (W, H) >= 1 px, got {heatmap_wh}")
    if not np.all(np.isfinite(uv[vis])):
        raise HeatmapError("render_heatmaps: joints_uv_hm has NaN/inf at visible joints")
    return uv, vis, amp, wh


def render_heatmaps(joints_uv_hm, visible, amplitude, heatmap_wh: Sequence[int], *,
                    sigma_px=None, out: np.ndarray | None = None) -> np.ndarray:
    """Renders the J input heatmaps of one view from the 2D joints of P people.

    Args:
      joints_uv_hm: [P, J, 2] joints in heatmap px (u right, v down).
      visible: [P, J] bool; invisible joints are not drawn (and do not count for sigma).
      amplitude: [P, J] peak value of each Gaussian (None: all 1).
      heatmap_wh: (W, H) heatmap size px.
      sigma_px: None for the reference's per-person sigma (``person_sigma_px``), or a
        scalar / [P] sigma in heatmap px.
      out: optional zero-filled float32 [J, H, W] buffer to render into (saves a copy
        when filling a [V, J, H, W] sample).

    Returns:
      [J, H, W] float32 heatmaps in [0, 1] (``out`` when given).

    References: VoxelPose ``generate_input_heatmap`` (PROTOCOLS.md 4).
    """
    uv, vis, amp, (width, height) = _check_people(joints_uv_hm, visible, amplitude, heatmap_wh)
    num_people, num_joints = vis.shape
    if sigma_px is None:
        sigma = person_sigma_px(uv, vis)
    else:
        sigma = np.broadcast_to(np.asarray(sigma_px, np.float64), (num_people,))
        if np.any(sigma <= 0) or not np.all(np.isfinite(sigma)):
            raise HeatmapError(f"render_heatmaps: sigma_px must be positive, got {sigma_px}")
    if out is None:
        out = np.zeros((num_joints, height, width), np.float32)
    elif out.shape != (num_joints, height, width) or out.dtype != np.float32:
        raise HeatmapError(f"render_heatmaps: out must be float32 {(num_joints, height, width)}, "
                           f"got {out.dtype} {out.shape}")
    # The reference truncates towards zero (python int()).
    centre = np.trunc(np.where(vis[..., None], uv, 0.0)).astype(np.int64)  # [P, J, 2]
    # Clipping each Gaussian to [0, 1] before the max equals clipping the max
    # (out starts at 0), and only the touched window is clipped.
    amp = np.maximum(amp, 0.0)
    for p in range(num_people):
        if sigma[p] <= 0:
            continue
        radius = int(np.floor(WINDOW_SIGMAS * sigma[p]))
        offsets = np.arange(-radius, radius + 1, dtype=np.float64)
        g1 = np.exp(-offsets ** 2 / (2.0 * sigma[p] ** 2))  # [K]
        patch = (g1[:, None] * g1[None, :]).astype(np.float32)  # [K, K] (dy, dx)
        for j in np.flatnonzero(vis[p] & (amp[p] > 0)):
            u, v = centre[p, j]
            # Window rows/cols clipped to the image; a slice keeps this cheap.
            r0, r1 = max(v - radius, 0), min(v + radius + 1, height)
            c0, c1 = max(u - radius, 0), min(u + radius + 1, width)
            if r0 >= r1 or c0 >= c1:
                continue
            window = out[j, r0:r1, c0:c1]
            piece = patch[r0 - v + radius:r1 - v + radius, c0 - u + radius:c1 - u + radius]
            value = piece * np.float32(amp[p, j])
            if amp[p, j] > 1.0:
                np.minimum(value, 1.0, out=value)
            np.maximum(window, value, out=window)
    return out


def sample_amplitudes(rng: np.random.Generator, num_people: int, variant: str,
                      num_joints: int = 17) -> np.ndarray:
    """The reference's per-joint peak-amplitude augmentation.

    Each joint gets 0.9 + N(0, 0.03) with p = 0.6, else 1.0; then, Shelf: elbows and
    knees x0.5 (p = 0.1), wrists and ankles x0.2 (p = 0.1), other joints x0.5
    (p = 0.05); Campus: elbows x0.5 and wrists x0.2 (p = 0.1), all others (knees and
    ankles included) x0.5 (p = 0.05).

    Args:
      rng: the sample's generator.
      num_people: P.
      variant: "shelf" or "campus".
      num_joints: J (COCO-17 ids are used for the joint groups).

    Returns:
      [P, J] float64 amplitudes.

    References: VoxelPose ``shelf_synthetic.py`` / ``campus_synthetic.py`` (PROTOCOLS.md 4).
    """
    if variant not in _AMPLITUDE_RULES:
        raise HeatmapError(f"sample_amplitudes: variant must be one of {AMPLITUDE_VARIANTS}, "
                           f"got {variant!r}")
    shape = (int(num_people), int(num_joints))
    base = np.where(rng.random(shape) < _BASE_PROB,
                    _BASE_MEAN + _BASE_STD * rng.standard_normal(shape), 1.0)
    factor = np.full(num_joints, _OTHER_FACTOR)
    prob = np.full(num_joints, _OTHER_PROB)
    for joints, f, p in _AMPLITUDE_RULES[variant]:
        joints = [j for j in joints if j < num_joints]
        factor[joints], prob[joints] = f, p
    hit = rng.random(shape) < prob[None, :]
    return np.where(hit, base * factor[None, :], base)


def sample_person_keep(rng: np.random.Generator, num_people: int,
                       dropout: float = SHELF_PERSON_DROPOUT) -> np.ndarray:
    """Shelf's person dropout for one view: [P] bool, False = left out (p = dropout)."""
    if not 0.0 <= dropout <= 1.0:
        raise HeatmapError(f"sample_person_keep: dropout must be in [0, 1], got {dropout}")
    return rng.random(int(num_people)) >= dropout


def render_detection_heatmaps(detections_uvs, image_wh, input_wh, heatmap_wh, *,
                              use_score: bool) -> np.ndarray:
    """Heatmaps of one view from real 2D detections (the reference test path).

    All 17 joints count as visible (for sigma and drawing); no augmentation.

    Args:
      detections_uvs: [P, J, 3] (u, v, score) in original-image px, P may be 0.
      image_wh: (W, H) original image size px.
      input_wh: (W_in, H_in) network input size px.
      heatmap_wh: (W_hm, H_hm) heatmap size px.
      use_score: amplitude = detection score (Shelf) if True, else 1.0 (Campus).

    Returns:
      [J, H_hm, W_hm] float32.

    References: VoxelPose ``shelf.py`` / ``campus.py`` test heatmaps (PROTOCOLS.md 1.7, 4).
    """
    det = np.asarray(detections_uvs, np.float64)
    if det.ndim != 3 or det.shape[-1] != 3:
        raise HeatmapError(f"render_detection_heatmaps: detections must be [P, J, 3] "
                           f"(u, v, score), got shape {det.shape}")
    uv_hm = image_to_heatmap_np(det[..., :2], image_wh, input_wh, heatmap_wh)
    amplitude = det[..., 2] if use_score else np.ones(det.shape[:2])
    return render_heatmaps(uv_hm, np.ones(det.shape[:2], bool), amplitude, heatmap_wh)


def image_to_input_np(uv, image_wh, input_wh) -> np.ndarray:
    """numpy float64 twin of the letterbox transform: original px -> input px.

    Uses ``transforms.letterbox_scale`` (PROTOCOLS.md 1.3); kept in numpy because the
    sampler calls it per view per sample, where a jax dispatch would dominate.
    """
    image = tuple(float(x) for x in np.asarray(image_wh, np.float64).reshape(2))
    s = _letterbox_scale(image, tuple(float(x) for x in input_wh))
    return s * (np.asarray(uv, np.float64) - np.asarray(image) / 2) + \
        np.asarray(input_wh, np.float64) / 2


@functools.lru_cache(maxsize=64)
def _letterbox_scale(image_wh: tuple[float, float], input_wh: tuple[float, float]) -> float:
    return float(transforms.letterbox_scale(image_wh, input_wh))


def image_to_heatmap_np(uv, image_wh, input_wh, heatmap_wh) -> np.ndarray:
    """numpy twin of ``transforms.image_to_heatmap``: original px -> heatmap px."""
    ratio = np.asarray(heatmap_wh, np.float64) / np.asarray(input_wh, np.float64)
    return image_to_input_np(uv, image_wh, input_wh) * ratio


@functools.lru_cache(maxsize=16)
def _grid_axes(grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return tuple(np.asarray(a, np.float64) for a in grid.axes_mm())


def root_target(roots_mm, valid, grid: VoxelGrid, sigma_mm: float = ROOT_SIGMA_MM) -> np.ndarray:
    """The CPN target: 3D Gaussians around each valid root on the capture grid.

    Args:
      roots_mm: [P, 3] root positions (mid-hip), world mm.
      valid: [P] bool, padded slots are False.
      grid: the capture-space ``VoxelGrid``.
      sigma_mm: Gaussian sigma in mm (200 in the reference).

    Returns:
      [X, Y, Z] float32 in [0, 1]: max over people of exp(-|v - r|^2 / (2 sigma^2)),
      zero outside each root's +-3 sigma box.

    References: VoxelPose ``generate_3d_target`` (PROTOCOLS.md 1.5 Target).
    """
    roots = np.asarray(roots_mm, np.float64)
    valid = np.asarray(valid, bool)
    if roots.ndim != 2 or roots.shape[1] != 3 or valid.shape != roots.shape[:1]:
        raise HeatmapError(f"root_target: expected roots_mm [P, 3] and valid [P], got "
                           f"{roots.shape} and {valid.shape}")
    if not sigma_mm > 0:
        raise HeatmapError(f"root_target: sigma_mm must be positive, got {sigma_mm}")
    if not np.all(np.isfinite(roots[valid])):
        raise HeatmapError("root_target: roots_mm has NaN/inf in valid slots")
    out = np.zeros(grid.shape, np.float32)  # [X, Y, Z]
    axes = _grid_axes(grid)
    for root in roots[valid]:
        # Separable Gaussian, each factor zeroed outside the +-3 sigma window.
        g = []
        for a in range(3):
            d = axes[a] - root[a]
            g.append(np.where(np.abs(d) <= WINDOW_SIGMAS * sigma_mm,
                              np.exp(-d * d / (2.0 * sigma_mm ** 2)), 0.0).astype(np.float32))
        np.maximum(out, g[0][:, None, None] * g[1][None, :, None] * g[2][None, None, :], out=out)
    return np.clip(out, 0.0, 1.0, out=out)
