"""A vectorised BVH reader and writer.

Handles any rotation channel order, position channels on any joint (Bandai-Namco puts six on
every joint; a child's position channels then replace its OFFSET), End Sites, and files with
many frames: the MOTION block is parsed with one ``numpy`` call, and forward kinematics is done
per joint over all frames at once. Units and up axis are left as in the file; the retargeting
step converts them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from diffcap.errors import InputError
from diffcap.geometry import axis_rotation

_ROT = {"Xrotation": "X", "Yrotation": "Y", "Zrotation": "Z"}
_POS = {"Xposition": 0, "Yposition": 1, "Zposition": 2}


@dataclass
class BvhJoint:
    name: str
    parent: int
    offset: np.ndarray  # (3,) in the file's unit, parent frame
    channels: list[str] = field(default_factory=list)
    is_end_site: bool = False


@dataclass
class BvhMotion:
    """A parsed BVH file: its joint tree and per-frame channel values (file units, degrees)."""

    joints: list[BvhJoint]
    frame_time: float
    channels: np.ndarray  # (frames, total channels), float64
    path: str = "<memory>"

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def num_frames(self) -> int:
        return self.channels.shape[0]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def local_transforms(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-joint local rotations (F, J, 3, 3) and local translations (F, J, 3), file units."""
        F, J = self.num_frames, len(self.joints)
        rot = torch.eye(3, dtype=torch.float64).repeat(F, J, 1, 1)
        trans = torch.from_numpy(np.stack([j.offset for j in self.joints])).expand(F, J, 3).clone()
        data = torch.from_numpy(self.channels)
        col = 0
        for ji, joint in enumerate(self.joints):
            n = len(joint.channels)
            if n == 0:
                continue
            block = data[:, col : col + n]
            col += n
            rot_cols = [k for k, c in enumerate(joint.channels) if c in _ROT]
            if rot_cols:
                order = "".join(_ROT[joint.channels[k]] for k in rot_cols)
                angles = block[:, rot_cols]
                R = torch.eye(3, dtype=torch.float64).expand(F, 3, 3)
                # Channel order is application order: R = R_a0 @ R_a1 @ ... (intrinsic).
                for k, axis in enumerate(order):
                    R = R @ axis_rotation(axis, torch.deg2rad(angles[:, k]))
                rot[:, ji] = R
            for k, c in enumerate(joint.channels):
                if c in _POS:
                    trans[:, ji, _POS[c]] = block[:, k]
        return rot, trans

    def rest_positions(self, local: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """(J, 3) joint positions with every rotation zero (file units): the rig's rest.

        Bones are the hierarchy's OFFSETs, or the first frame's position channels on a joint
        that has them (they replace the OFFSET in every frame). ``local``: this motion's
        :meth:`local_transforms` when the caller already has them.
        """
        if self.num_frames:
            offsets = (local or self.local_transforms())[1][0]
        else:
            offsets = torch.from_numpy(np.stack([j.offset for j in self.joints]))
        pos: list[torch.Tensor] = []
        for joint, off in zip(self.joints, offsets, strict=True):
            pos.append(off if joint.parent < 0 else pos[joint.parent] + off)
        return torch.stack(pos)

    def global_transforms(self, local: tuple[torch.Tensor, torch.Tensor] | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """Global rotations (F, J, 3, 3) and positions (F, J, 3) in the file's world frame and unit
        (``local``: this motion's :meth:`local_transforms` when the caller already has them)."""
        local_r, local_t = local or self.local_transforms()
        J = len(self.joints)
        glob_r: list[torch.Tensor] = [None] * J  # type: ignore[list-item]
        glob_p: list[torch.Tensor] = [None] * J  # type: ignore[list-item]
        for ji, joint in enumerate(self.joints):
            if joint.parent < 0:
                glob_r[ji], glob_p[ji] = local_r[:, ji], local_t[:, ji]
            else:
                pr, pp = glob_r[joint.parent], glob_p[joint.parent]
                glob_r[ji] = pr @ local_r[:, ji]
                glob_p[ji] = pp + (pr @ local_t[:, ji, :, None])[..., 0]
        return torch.stack(glob_r, 1), torch.stack(glob_p, 1)


def _tokens(text: str):
    for line_no, line in enumerate(text.splitlines(), 1):
        for tok in line.split():
            yield line_no, tok


def parse_bvh(text: str, path: str | Path = "<memory>") -> BvhMotion:
    """Parse BVH text; raises :class:`InputError` naming the file, line and problem."""
    head, sep, motion = text.partition("MOTION")
    if not sep:
        raise InputError(path, "no MOTION section (truncated or not a BVH file)")
    toks = list(_tokens(head))
    if not toks or toks[0][1] != "HIERARCHY":
        raise InputError(path, "does not start with HIERARCHY")
    joints: list[BvhJoint] = []
    stack: list[int] = []
    i = 1

    def need(k: int, what: str) -> list[str]:
        if i + k > len(toks):
            raise InputError(path, f"hierarchy ends early while reading {what}")
        return [t for _, t in toks[i : i + k]]

    pending_parent = -1
    while i < len(toks):
        line, tok = toks[i]
        if tok in ("ROOT", "JOINT"):
            (name,) = need(2, tok)[1:]
            joints.append(BvhJoint(name, stack[-1] if stack else -1, np.zeros(3)))
            pending_parent = len(joints) - 1
            i += 2
        elif tok == "End":
            need(2, "End Site")
            if not stack:
                raise InputError(path, f"line {line}: End Site outside any joint")
            parent = stack[-1]
            joints.append(BvhJoint(f"{joints[parent].name}_End", parent, np.zeros(3), is_end_site=True))
            pending_parent = len(joints) - 1
            i += 2
        elif tok == "{":
            if pending_parent < 0:
                raise InputError(path, f"line {line}: '{{' without a joint")
            stack.append(pending_parent)
            pending_parent = -1
            i += 1
        elif tok == "}":
            if not stack:
                raise InputError(path, f"line {line}: unbalanced '}}'")
            stack.pop()
            i += 1
        elif tok == "OFFSET":
            vals = need(4, "OFFSET")[1:]
            try:
                joints[stack[-1]].offset = np.array([float(v) for v in vals])
            except (ValueError, IndexError) as e:
                raise InputError(path, f"line {line}: bad OFFSET {vals}") from e
            i += 4
        elif tok == "CHANNELS":
            try:
                n = int(need(2, "CHANNELS")[1])
            except ValueError as e:
                raise InputError(path, f"line {line}: bad CHANNELS count") from e
            names = need(2 + n, "CHANNELS")[2:]
            bad = [c for c in names if c not in _ROT and c not in _POS]
            if bad:
                raise InputError(path, f"line {line}: unknown channel(s) {bad}")
            joints[stack[-1]].channels = names
            i += 2 + n
        else:
            raise InputError(path, f"line {line}: unexpected token {tok!r} in HIERARCHY")
    if stack:
        raise InputError(path, "hierarchy has unclosed '{'")
    if not joints:
        raise InputError(path, "no joints in HIERARCHY")

    lines = motion.strip().split("\n", 2)
    try:
        if not (lines[0].strip().startswith("Frames:") and lines[1].strip().startswith("Frame Time:")):
            raise ValueError
        n_frames = int(lines[0].split(":")[1])
        frame_time = float(lines[1].split(":")[1])
    except (IndexError, ValueError) as e:
        raise InputError(path, "MOTION section lacks 'Frames:' / 'Frame Time:'") from e
    if not 1e-3 <= frame_time <= 1.0:  # 1000 fps to 1 fps; also refuses NaN and inf
        raise InputError(path, f"Frame Time must be 0.001 to 1 second per frame, got {frame_time}")
    n_ch = sum(len(j.channels) for j in joints)
    body = lines[2] if len(lines) > 2 else ""
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError as e:
        raise InputError(path, f"non-numeric value in MOTION data ({e})") from e
    if values.size != n_frames * n_ch:
        got = values.size / max(n_ch, 1)
        raise InputError(
            path, f"MOTION holds {got:.1f} frames of {n_ch} channels, header says {n_frames} "
            "(truncated file?)"
        )
    if not np.isfinite(values).all():
        raise InputError(path, "MOTION data contains NaN or infinity")
    return BvhMotion(joints, frame_time, values.reshape(n_frames, n_ch), str(path))


def read_bvh(path: str | Path) -> BvhMotion:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror}") from e
    return parse_bvh(text, path)


def format_bvh(m: BvhMotion) -> str:
    """BVH text for a :class:`BvhMotion` (round-trips through :func:`parse_bvh`).

    Joints are written depth first, and each frame's values in that order, whatever the order
    of ``m.joints`` (a hierarchy built by hand need not list each subtree contiguously).
    """
    out = ["HIERARCHY"]
    kids: dict[int, list[int]] = {}
    for ji, j in enumerate(m.joints):
        kids.setdefault(j.parent, []).append(ji)
    starts = np.cumsum([0] + [len(j.channels) for j in m.joints])
    columns: list[int] = []

    def emit(ji: int, depth: int) -> None:
        columns.extend(range(starts[ji], starts[ji + 1]))
        j, pad = m.joints[ji], "  " * depth
        if j.is_end_site:
            out.append(f"{pad}End Site")
        else:
            out.append(f"{pad}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}  OFFSET {' '.join(f'{v:.6f}' for v in j.offset)}")
        if j.channels:
            out.append(f"{pad}  CHANNELS {len(j.channels)} {' '.join(j.channels)}")
        for c in kids.get(ji, []):
            emit(c, depth + 1)
        out.append(f"{pad}}}")

    for root in kids.get(-1, []):
        emit(root, 0)
    out += ["MOTION", f"Frames: {m.num_frames}", f"Frame Time: {m.frame_time:.6f}"]
    out += [" ".join(f"{v:.6f}" for v in row) for row in m.channels[:, columns]]
    return "\n".join(out) + "\n"


def write_bvh(m: BvhMotion, path: str | Path) -> None:
    """Write atomically: a partial file never replaces a good one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(format_bvh(m), encoding="utf-8")
    tmp.replace(path)
