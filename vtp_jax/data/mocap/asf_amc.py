"""Acclaim ASF (skeleton) + AMC (motion) reader with numpy forward kinematics (CMU mocap).

ASF: ``:units`` (``length`` scale, ``angle deg|rad``), ``:root`` (``order``, ``axis``,
``position``, ``orientation``), ``:bonedata`` (``begin``/``end`` blocks with ``name``,
``direction``, ``length``, ``axis a b c ORDER``, ``dof``), ``:hierarchy`` (``parent child ...``).
AMC: header lines (``#``, ``:``), then per frame an integer line followed by ``bone v1 v2 ...``.

Forward kinematics follows the Acclaim / CMU convention (as in the CMU ``amc_to_matrix`` code
and CalciferZh/AMCParser):
  * ``C_b`` = rotation from the bone's ``axis`` angles in the given order as fixed-frame
    (extrinsic) rotations: ``axis ax ay az XYZ`` gives ``C = Rz @ Ry @ Rx``.
  * ``M_b`` = rotation from the frame's dof angles, again extrinsic in the listed dof order.
  * ``L_b = L_parent @ C_b @ M_b @ C_b^-1`` (``L_root = C_root @ M_root @ C_root^-1``).
  * The bone's end point is ``start + length * L_b @ direction`` (``direction`` is given in the
    global frame of the rest pose); a bone starts where its parent ends; the root sits at
    ``position + (TX, TY, TZ)``.
Positions are returned in ASF units; ``metres_per_unit`` converts them (``:length 0.45`` means
one unit is 1/0.45 inch, i.e. ``0.0254 / 0.45`` m). The CMU skeleton is y up.
"""

import dataclasses
import pathlib

import numpy as np
from scipy.spatial.transform import Rotation


_ROT_DOFS = ("rx", "ry", "rz")
_ROOT_CHANNELS = ("tx", "ty", "tz", "rx", "ry", "rz")


class AsfAmcError(ValueError):
    """An ASF or AMC file is malformed; the message names the file, line and expectation."""


@dataclasses.dataclass(frozen=True)
class AsfBone:
    """One ASF bone: unit ``direction`` [3], ``length`` (ASF units), ``axis`` rotation [3, 3],
    ``dof`` names (subset of rx, ry, rz, in AMC column order) and ``parent`` (-1 = root)."""

    name: str
    direction: np.ndarray
    length: float
    axis: np.ndarray
    dof: tuple[str, ...]
    parent: int


@dataclasses.dataclass(frozen=True)
class AsfSkeleton:
    """A parsed ASF file. ``bones`` are ordered parents-first; index -1 means the root."""

    bones: tuple[AsfBone, ...]
    root_order: tuple[str, ...]
    root_axis: np.ndarray
    root_position: np.ndarray
    length_scale: float
    degrees: bool
    source: str = "<string>"

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bones)

    @property
    def metres_per_unit(self) -> float:
        """Metres per ASF length unit (``:units length s`` means one unit = 1/s inch)."""
        return 0.0254 / self.length_scale

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.source}: no bone named {name!r}") from None


@dataclasses.dataclass(frozen=True)
class AmcMotion:
    """A parsed AMC file: ``root`` [F, 6] (root channels in ASF root order) and per bone
    [F, len(dof)] angle arrays in ``bones`` (file units; bones absent from the file are zero)."""

    root: np.ndarray
    bones: dict
    source: str = "<string>"

    @property
    def num_frames(self) -> int:
        return int(self.root.shape[0])


def _euler_matrix(order: str, angles, degrees: bool) -> np.ndarray:
    """Extrinsic (fixed-frame) rotations in ``order`` (lower-case), [..., 3, 3]."""
    if not order:
        shape = np.shape(angles)[:-1]
        return np.broadcast_to(np.eye(3), shape + (3, 3))
    return Rotation.from_euler(order, angles, degrees=degrees).as_matrix()


def _floats(words, where: str, count: int | None = None) -> list[float]:
    try:
        values = [float(w) for w in words]
    except ValueError:
        raise AsfAmcError(f"{where}: expected numbers, got {' '.join(words)!r}") from None
    if count is not None and len(values) != count:
        raise AsfAmcError(f"{where}: expected {count} numbers, got {len(values)}")
    return values


def parse_asf(text: str, source: str = "<string>") -> AsfSkeleton:
    """Parses the text of an ASF skeleton file.

    Args:
      text: the whole file.
      source: name for error messages.

    Returns:
      The skeleton.

    Raises:
      AsfAmcError: on a malformed section, an unknown dof or a hierarchy naming unknown bones.
    """
    section, units, root, raw_bones, hierarchy = None, {}, {}, {}, []
    current = None
    for n, line in enumerate(text.splitlines(), 1):
        words = line.split("#", 1)[0].split()
        where = f"{source}: line {n}"
        if not words:
            continue
        if words[0].startswith(":"):
            section = words[0][1:].lower()
            continue
        key = words[0].lower()
        if section == "units" and len(words) >= 2:
            units[key] = words[1]
        elif section == "root":
            root[key] = (words[1:], where)
        elif section == "bonedata":
            if key == "begin":
                current = {}
            elif key == "end":
                if current is None or "name" not in current:
                    raise AsfAmcError(f"{where}: bone block without a 'name'")
                raw_bones[current["name"][0][0]] = current
                current = None
            elif current is not None:
                current[key] = (words[1:], where)
            # limits continuation lines "(a b)" are ignored: FK does not clamp.
        elif section == "hierarchy" and key not in ("begin", "end"):
            hierarchy.append((words, where))

    try:
        length_scale = float(units.get("length", 1.0))
    except ValueError:
        raise AsfAmcError(f"{source}: :units length: expected a number") from None
    angle = units.get("angle", "deg").lower()
    if angle not in ("deg", "rad"):
        raise AsfAmcError(f"{source}: :units angle: expected 'deg' or 'rad', got {angle!r}")
    degrees = angle == "deg"

    def root_field(key, default):
        return root[key] if key in root else (default, f"{source}: :root")

    order_words, where = root_field("order", ["TX", "TY", "TZ", "RX", "RY", "RZ"])
    root_order = tuple(w.lower() for w in order_words)
    if sorted(root_order) != sorted(_ROOT_CHANNELS):
        raise AsfAmcError(f"{where}: :root order: expected TX TY TZ RX RY RZ in some order, got "
                          f"{' '.join(order_words)}")
    axis_words, where = root_field("axis", ["XYZ"])
    orient, where_o = root_field("orientation", ["0", "0", "0"])
    root_axis = _axis_matrix(axis_words[0], _floats(orient, where_o, 3), degrees, where)
    pos, where_p = root_field("position", ["0", "0", "0"])
    root_position = np.array(_floats(pos, where_p, 3))

    children = {"root": []}
    for words, where in hierarchy:
        for w in words:
            if w != "root" and w not in raw_bones:
                raise AsfAmcError(f"{where}: :hierarchy names unknown bone {w!r}")
        children.setdefault(words[0], []).extend(words[1:])
    bones, index = [], {"root": -1}
    stack = list(reversed(children["root"]))
    while stack:  # depth-first from the root so that parents precede children
        name = stack.pop()
        raw = raw_bones[name]
        parent = next(p for p, cs in children.items() if name in cs)
        bones.append(_make_bone(name, raw, index[parent], degrees, source))
        index[name] = len(bones) - 1
        stack.extend(reversed(children.get(name, [])))
    if not bones:
        raise AsfAmcError(f"{source}: no bones reachable from 'root' in :hierarchy")
    return AsfSkeleton(tuple(bones), root_order, root_axis, root_position, length_scale,
                       degrees, source)


def _axis_matrix(order: str, angles, degrees: bool, where: str) -> np.ndarray:
    order = order.lower()
    if sorted(order) != ["x", "y", "z"]:
        raise AsfAmcError(f"{where}: axis order: expected a permutation of XYZ, got {order!r}")
    by_axis = dict(zip("xyz", angles))
    return _euler_matrix(order, [by_axis[a] for a in order], degrees)


def _make_bone(name, raw, parent, degrees, source) -> AsfBone:
    for key in ("direction", "length", "axis"):
        if key not in raw:
            raise AsfAmcError(f"{source}: bone {name!r}: missing '{key}'")
    words, where = raw["direction"]
    direction = np.array(_floats(words, f"{where} (direction of {name!r})", 3))
    norm = np.linalg.norm(direction)
    if norm > 0:
        direction = direction / norm
    words, where = raw["length"]
    length = _floats(words[:1], f"{where} (length of {name!r})", 1)[0]
    words, where = raw["axis"]
    if len(words) != 4:
        raise AsfAmcError(f"{where}: bone {name!r}: axis: expected 'a b c ORDER'")
    axis = _axis_matrix(words[3], _floats(words[:3], where, 3), degrees, where)
    dof = tuple(w.lower() for w in raw.get("dof", ([], None))[0])
    for d in dof:
        if d not in _ROT_DOFS:
            raise AsfAmcError(f"{raw['dof'][1]}: bone {name!r}: dof {d!r} not supported "
                              "(expected rx, ry, rz)")
    return AsfBone(name, direction, length, axis, dof, parent)


def load_asf(path) -> AsfSkeleton:
    """Reads and parses an ASF file (see ``parse_asf``)."""
    path = pathlib.Path(path)
    return parse_asf(path.read_text(errors="replace"), source=str(path))


def parse_amc(text: str, skeleton: AsfSkeleton, source: str = "<string>") -> AmcMotion:
    """Parses the text of an AMC motion file for ``skeleton``.

    Raises:
      AsfAmcError: on an unknown bone, a wrong number of values, or an empty motion.
    """
    dof_count = {b.name: len(b.dof) for b in skeleton.bones}
    dof_count["root"] = 6
    values = {name: [] for name in dof_count}
    frame_of = {name: [] for name in dof_count}
    frame = -1
    for n, line in enumerate(text.splitlines(), 1):
        words = line.split()
        if not words or words[0].startswith(("#", ":")):
            continue
        if len(words) == 1 and words[0].isdigit():
            frame += 1
            continue
        name = words[0]
        where = f"{source}: line {n}"
        if frame < 0:
            raise AsfAmcError(f"{where}: bone values before the first frame number")
        if name not in dof_count:
            raise AsfAmcError(f"{where}: bone {name!r} is not in {skeleton.source}")
        values[name].append(_floats(words[1:], f"{where} ({name})", dof_count[name]))
        frame_of[name].append(frame)
    num_frames = frame + 1
    if num_frames == 0:
        raise AsfAmcError(f"{source}: no frames")
    arrays = {}
    for name, rows in values.items():
        arr = np.zeros((num_frames, dof_count[name]))
        if rows:
            arr[np.asarray(frame_of[name])] = np.asarray(rows).reshape(-1, dof_count[name])
        arrays[name] = arr
    if len(values["root"]) != num_frames:
        raise AsfAmcError(f"{source}: 'root' given in {len(values['root'])} of {num_frames} "
                          "frames")
    return AmcMotion(arrays.pop("root"), arrays, source)


def load_amc(path, skeleton: AsfSkeleton) -> AmcMotion:
    """Reads and parses an AMC file (see ``parse_amc``)."""
    path = pathlib.Path(path)
    return parse_amc(path.read_text(errors="replace"), skeleton, source=str(path))


def forward_kinematics(skeleton: AsfSkeleton, motion: AmcMotion, frames=None) -> np.ndarray:
    """Bone end points (and the root) of every frame, vectorised over frames.

    Args:
      skeleton: the ASF skeleton.
      motion: an AMC motion of that skeleton.
      frames: optional index array or slice into the motion's frames.

    Returns:
      [F, 1 + num_bones, 3] float64 positions in ASF units (index 0 = root, then
      ``skeleton.bones`` order; each bone's entry is its END point, e.g. ``ltibia`` = left ankle).
    """
    sel = slice(None) if frames is None else frames
    root = motion.root[sel].reshape(-1, 6)  # [F, 6]
    col = {c: k for k, c in enumerate(skeleton.root_order)}
    trans = root[:, [col["tx"], col["ty"], col["tz"]]] + skeleton.root_position  # [F, 3]
    rot_order = "".join(c[1] for c in skeleton.root_order if c.startswith("r"))
    m_root = _euler_matrix(rot_order, root[:, [col["r" + a] for a in rot_order]],
                           skeleton.degrees)
    c_root = skeleton.root_axis
    glob = [c_root @ m_root @ c_root.T]  # [F, 3, 3]
    pos = [trans]
    for bone in skeleton.bones:
        angles = motion.bones[bone.name][sel].reshape(trans.shape[0], len(bone.dof))  # [F, d]
        m = _euler_matrix("".join(d[1] for d in bone.dof), angles, skeleton.degrees)
        local = bone.axis @ m @ bone.axis.T  # [F, 3, 3]
        g = np.matmul(glob[bone.parent + 1], local)
        glob.append(g)
        pos.append(pos[bone.parent + 1] + bone.length * (g @ bone.direction))  # [F, 3]
    return np.stack(pos, axis=1)  # [F, 1 + B, 3]
