"""A small BVH (Biovision hierarchy) reader and numpy forward kinematics.

Supported: ``HIERARCHY`` with ``ROOT``/``JOINT``/``End Site`` blocks, ``OFFSET`` and ``CHANNELS``
(any subset and order of ``X/Y/Zposition`` and ``X/Y/Zrotation``, e.g. 3 or 6 channels per
joint), then ``MOTION`` with ``Frames:``, ``Frame Time:`` and one line of numbers per frame.

Conventions (the usual BVH ones, e.g. Blender's importer and the CMU/cgspeed conversions):
  * Rotation channels compose in the order they are listed, as intrinsic rotations: channels
    ``Zrotation Xrotation Yrotation`` give ``R_local = Rz @ Rx @ Ry`` (degrees).
  * A joint's local translation is its ``OFFSET``; a position channel present on the joint
    *replaces* that component of the offset. Bandai-Namco clips carry 6 channels on every joint
    whose position values equal the offsets, which only this reading keeps consistent. For a
    root whose OFFSET is not zero (the iClone rig) the two readings differ by a constant shift
    of the whole body, which the floor normalisation of the pose banks removes.
  * ``p_child = p_parent + R_parent_global @ t_child`` and ``R_global = R_parent_global @ R_local``.
  * End Sites become extra joints named ``"<parent>_End"`` with no channels.
Units and axes are the file's (often y up, cm or m); nothing is converted here.
"""

import dataclasses
import pathlib
import re

import numpy as np
from scipy.spatial.transform import Rotation


_POSITION_AXES = {"xposition": 0, "yposition": 1, "zposition": 2}
_ROTATION_AXES = {"xrotation": "X", "yrotation": "Y", "zrotation": "Z"}


class BvhError(ValueError):
    """A BVH file is malformed; the message names the file, line and what was expected."""


@dataclasses.dataclass(frozen=True)
class BvhClip:
    """A parsed BVH file.

    Attributes:
      names: [J] joint names in file order (End Sites as ``"<parent>_End"``).
      parents: [J] int index of each joint's parent, -1 for the root(s).
      offsets: [J, 3] float64 OFFSET of each joint (file units, parent frame).
      channels: [J] tuples of lower-case channel names, e.g. ``("zrotation", "xrotation")``.
      channel_start: [J] int column of the joint's first channel in ``motion``.
      motion: [F, C] float64 channel values per frame (degrees for rotations).
      frame_time: seconds per frame.
      source: where the clip came from (for error messages).
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    channel_start: np.ndarray
    motion: np.ndarray
    frame_time: float
    source: str = "<string>"

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (raises KeyError naming the file)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.source}: no joint named {name!r}") from None


class _Tokens:
    """Whitespace tokens with line numbers, for error messages."""

    def __init__(self, text: str, source: str):
        self.items = [(tok, n + 1) for n, line in enumerate(text.splitlines())
                      for tok in line.split()]
        self.pos = 0
        self.source = source

    def error(self, expected: str) -> BvhError:
        if self.pos < len(self.items):
            tok, line = self.items[self.pos]
            return BvhError(f"{self.source}: line {line}: expected {expected}, got {tok!r}")
        return BvhError(f"{self.source}: unexpected end of file, expected {expected}")

    def next(self, expected: str) -> str:
        if self.pos >= len(self.items):
            raise self.error(expected)
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def expect(self, word: str) -> None:
        if self.peek() is None or self.peek().upper() != word.upper():
            raise self.error(repr(word))
        self.pos += 1

    def number(self, what: str) -> float:
        tok = self.next(what)
        try:
            return float(tok)
        except ValueError:
            self.pos -= 1
            raise self.error(what) from None


def parse_bvh(text: str, source: str = "<string>") -> BvhClip:
    """Parses the text of a BVH file.

    Args:
      text: the whole file.
      source: a name for error messages (the path).

    Returns:
      The clip (see ``BvhClip``).

    Raises:
      BvhError: on any syntax error, unknown channel, or a frame with the wrong number of values.
    """
    # Only the header is tokenised with line numbers; the (large) motion block is read in one go.
    lines = text.splitlines()
    motion_line = next((n for n, line in enumerate(lines)
                        if line.strip().upper() == "MOTION"), None)
    if motion_line is None:
        raise BvhError(f"{source}: no MOTION line (expected after the HIERARCHY)")
    toks = _Tokens("\n".join(lines[:motion_line]), source)
    names, parents, offsets, channels = [], [], [], []
    toks.expect("HIERARCHY")

    def parse_joint(parent: int, kind: str) -> None:
        if kind == "END":
            toks.expect("Site")
            name = f"{names[parent]}_End"
        else:
            name = toks.next("a joint name")
        index = len(names)
        names.append(name)
        parents.append(parent)
        toks.expect("{")
        toks.expect("OFFSET")
        offsets.append([toks.number(f"OFFSET value of {name!r}") for _ in range(3)])
        joint_channels = ()
        if kind != "END":
            toks.expect("CHANNELS")
            count = toks.number(f"channel count of {name!r}")
            if count != int(count) or not 0 <= count <= 6:
                raise BvhError(f"{source}: joint {name!r}: CHANNELS count must be 0..6, got "
                               f"{count}")
            joint_channels = tuple(toks.next(f"a channel name of {name!r}").lower()
                                   for _ in range(int(count)))
            for ch in joint_channels:
                if ch not in _POSITION_AXES and ch not in _ROTATION_AXES:
                    raise BvhError(f"{source}: joint {name!r}: unknown channel {ch!r} (expected "
                                   "X/Y/Zposition or X/Y/Zrotation)")
            if len(set(joint_channels)) != len(joint_channels):
                raise BvhError(f"{source}: joint {name!r}: repeated channel in {joint_channels}")
        channels.append(joint_channels)
        while True:
            word = toks.next(f"JOINT, End Site or '}}' inside {name!r}")
            if word == "}":
                return
            if word.upper() == "JOINT" and kind != "END":
                parse_joint(index, "JOINT")
            elif word.upper() == "END" and kind != "END":
                parse_joint(index, "END")
            else:
                toks.pos -= 1
                raise toks.error(f"JOINT, End Site or '}}' inside {name!r}")

    while toks.peek() is not None and toks.peek().upper() == "ROOT":
        toks.pos += 1
        parse_joint(-1, "ROOT")
    if not names:
        raise toks.error("ROOT")
    if toks.peek() is not None:
        raise toks.error("MOTION after the last ROOT")
    rest = [n for n in range(motion_line + 1, len(lines)) if lines[n].strip()]
    header = {}
    for key, n in zip(("Frames", "Frame Time"), rest[:2]):
        match = re.fullmatch(rf"\s*{key}:\s*(\S+)\s*", lines[n], flags=re.IGNORECASE)
        try:
            header[key] = float(match.group(1)) if match else None
        except ValueError:
            header[key] = None
        if header[key] is None:
            raise BvhError(f"{source}: line {n + 1}: expected '{key}: <number>', got "
                           f"{lines[n].strip()!r}")
    if len(header) < 2:
        raise BvhError(f"{source}: MOTION: expected 'Frames:' and 'Frame Time:' lines")
    num_frames, frame_time = header["Frames"], header["Frame Time"]
    if num_frames != int(num_frames) or num_frames < 0:
        raise BvhError(f"{source}: Frames: expected a non-negative integer, got {num_frames}")
    if not frame_time > 0:
        raise BvhError(f"{source}: Frame Time: expected a positive number, got {frame_time}")
    counts = np.array([len(c) for c in channels])
    num_channels = int(counts.sum())
    values = " ".join(lines[n] for n in rest[2:]).split()
    expected = int(num_frames) * num_channels
    if len(values) != expected:
        raise BvhError(f"{source}: MOTION: expected {int(num_frames)} frames x {num_channels} "
                       f"channels = {expected} numbers, got {len(values)}")
    try:
        motion = np.array(values, np.float64).reshape(int(num_frames), num_channels)
    except ValueError as e:
        raise BvhError(f"{source}: MOTION: non-numeric value ({e})") from None
    return BvhClip(
        names=tuple(names), parents=np.array(parents, np.int64),
        offsets=np.array(offsets, np.float64).reshape(-1, 3), channels=tuple(channels),
        channel_start=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64),
        motion=motion, frame_time=float(frame_time), source=source)


def load_bvh(path) -> BvhClip:
    """Reads and parses a BVH file (see ``parse_bvh``)."""
    path = pathlib.Path(path)
    return parse_bvh(path.read_text(errors="replace"), source=str(path))


def _ancestors_closure(parents: np.ndarray, wanted) -> list[int]:
    """Sorted indices of ``wanted`` and all their ancestors (parents precede children)."""
    keep = set()
    for j in wanted:
        while j >= 0 and j not in keep:
            keep.add(j)
            j = int(parents[j])
    return sorted(keep)


def forward_kinematics(clip: BvhClip, joints=None, frames=None) -> np.ndarray:
    """Global joint positions of every frame, vectorised over frames.

    Args:
      clip: a parsed clip.
      joints: optional joint names or indices to return (default: all joints in file order).
        Only these and their ancestors are computed.
      frames: optional index array or slice into the clip's frames (default: all).

    Returns:
      [F, J, 3] float64 positions in the file's units and axes.
    """
    motion = clip.motion[frames] if frames is not None else clip.motion
    motion = motion.reshape(-1, motion.shape[-1])  # [F, C]
    if joints is None:
        wanted = list(range(len(clip.names)))
    else:
        wanted = [clip.index(j) if isinstance(j, str) else int(j) for j in joints]
    num_frames = motion.shape[0]
    pos, rot = {}, {}
    for j in _ancestors_closure(clip.parents, wanted):
        chans, start = clip.channels[j], int(clip.channel_start[j])
        trans = np.broadcast_to(clip.offsets[j], (num_frames, 3)).copy()  # [F, 3]
        order, rot_cols = "", []
        for k, ch in enumerate(chans):
            if ch in _POSITION_AXES:
                trans[:, _POSITION_AXES[ch]] = motion[:, start + k]
            else:
                order += _ROTATION_AXES[ch]
                rot_cols.append(start + k)
        if order:
            # Upper-case axes = intrinsic rotations in the listed order (R = R1 @ R2 @ R3).
            local = Rotation.from_euler(order, motion[:, rot_cols], degrees=True).as_matrix()
        else:
            local = np.broadcast_to(np.eye(3), (num_frames, 3, 3))
        parent = int(clip.parents[j])
        if parent < 0:
            pos[j], rot[j] = trans, local
        else:
            pos[j] = pos[parent] + np.einsum("fij,fj->fi", rot[parent], trans)  # [F, 3]
            rot[j] = np.matmul(rot[parent], local)  # [F, 3, 3]
    return np.stack([pos[j] for j in wanted], axis=1)  # [F, J, 3]
