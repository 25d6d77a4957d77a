"""glTF 2.0 output of a capture (``.glb`` binary or ``.gltf`` with its buffer embedded), written
with numpy, json and struct only; Blender, three.js and game engines open it as it is.

Contents: one node per SMPL-24 joint, named as :data:`~diffcap.indices.JOINT_NAMES` and nested
as :data:`~diffcap.indices.PARENTS` (``pelvis`` is the root node of the scene); a skin over the
24 joints (``inverseBindMatrices`` of the bind pose) so that a mesh can be bound; one animation
``capture`` with a rotation channel per joint (the local rotations, quaternions x, y, z, w) and a
translation channel on the pelvis (its world position), one key per frame at ``frame / fps``
seconds, LINEAR. With an SMPL model (:class:`~diffcap.body.smpl.SmplModel`) a mesh ``body`` is
also written, skinned to the joints (JOINTS_0 / WEIGHTS_0: each vertex's four largest SMPL
weights, normalised).

Frames and units: those of the project and of glTF alike: Y up, metres, right-handed; the rest
pose (the nodes' own transforms and the bind pose) is the subject's T-pose facing +Z with the
subject's left along +X, its pelvis at the first frame's position; a joint's rest translation is
its rest offset from :class:`~diffcap.body.skeleton.Skeleton` (the bones the capture was built on).

The mesh is the SMPL template (zero betas) moved onto those bones: each vertex shifts by the
skinning-weighted displacement of the joints from the template's rest joints to the capture's.
Pose blend shapes are not written (glTF skinning is linear blend skinning only).
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from diffcap.atomic import write_bytes_atomic
from diffcap.body.skeleton import forward_kinematics
from diffcap.body.smpl import SmplModel
from diffcap.errors import InputError
from diffcap.geometry import matrix_to_quat
from diffcap.indices import JOINT_NAMES, NUM_JOINTS, PARENTS

GLTF_SUFFIXES = (".glb", ".gltf")
GLTF_FORMAT = "diffcap-capture-gltf"
GLTF_VERSION = 1
GLB_MAGIC = b"glTF"
GLB_JSON = b"JSON"
GLB_BIN = b"BIN\x00"
WEIGHTS_PER_VERTEX = 4

_FLOAT, _UINT, _USHORT, _UBYTE = 5126, 5125, 5123, 5121
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_COMPONENTS = {np.dtype(np.float32): _FLOAT, np.dtype(np.uint32): _UINT,
               np.dtype(np.uint16): _USHORT, np.dtype(np.uint8): _UBYTE}  # fmt: skip


@dataclass(frozen=True)
class SkinnedMesh:
    """A mesh in the bind pose: ``vertices`` (V, 3) m, ``faces`` (F, 3), the ``joints`` (V, 4)
    and ``weights`` (V, 4) of its skinning (rows sum to 1)."""

    vertices: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray


def top_weights(weights: np.ndarray, k: int = WEIGHTS_PER_VERTEX) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` largest weights of each row of (V, J) ``weights`` and their joints, normalised
    to sum 1, largest first; joints of zero weight are reported as joint 0."""
    w = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
    idx = np.argsort(-w, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(w, idx, axis=1)
    total = top.sum(axis=1, keepdims=True)
    if (total <= 0).any():
        raise ValueError(f"{int((total <= 0).sum())} vertices have no positive skinning weight")
    top = top / total
    idx = np.where(top > 0, idx, 0)
    return idx.astype(np.uint8), top.astype(np.float32)


def smpl_bind_mesh(smpl: SmplModel, bind_joints: np.ndarray, where: str | Path = "smpl") -> SkinnedMesh:
    """The SMPL template (zero betas) moved onto the skeleton whose bind-pose joints are
    ``bind_joints`` (24, 3) m: vertex v goes to ``v + sum_j w_vj (bind_joints[j] - J_smpl[j])``."""
    w = smpl.weights.double().numpy()
    faces = smpl.faces.numpy().astype(np.int64)
    n = smpl.num_vertices
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.size == 0:
        raise InputError(where, f"'f' has shape {faces.shape}, expected (F, 3)")
    if faces.min() < 0 or faces.max() >= n:
        raise InputError(where, f"'f' refers to vertices outside 0..{n - 1}")
    try:
        joints, weights = top_weights(w)
    except ValueError as e:
        raise InputError(where, f"'weights': {e}") from None
    shift = np.asarray(bind_joints, dtype=np.float64) - smpl.rest_joints().double().numpy()
    verts = smpl.v_template.double().numpy() + w @ shift
    return SkinnedMesh(verts, faces, joints, weights)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals; +Y where a vertex has no face of any area."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(v)
    for c in range(3):
        np.add.at(normals, faces[:, c], fn)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.where(length > 1e-12, normals / np.maximum(length, 1e-12), [0.0, 1.0, 0.0])


def _continuous(q: np.ndarray) -> np.ndarray:
    """Quaternions (N, ..., 4) with signs flipped so that each key is within 90 degrees of the
    previous one in 4D (the same rotations; LINEAR interpolation then takes the short way)."""
    if len(q) < 2:
        return q
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    sign = np.concatenate([np.ones((1, *dots.shape[1:])), np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)])
    return q * sign[..., None]


class _Buffer:
    """The one binary buffer of the file: bufferViews and accessors appended 4-byte aligned."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, target: int | None = None, minmax: bool = False,
            mat4: bool = False) -> int:
        a = np.ascontiguousarray(array)
        per = 16 if mat4 else (1 if a.ndim == 1 else a.shape[-1])
        data = a.tobytes()
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        pad = (-len(data)) % 4
        self.chunks.append(data + b"\x00" * pad)
        self.size += len(data) + pad
        acc = {"bufferView": len(self.views) - 1, "componentType": _COMPONENTS[a.dtype],
               "count": int(a.size // per), "type": _TYPES[per]}  # fmt: skip
        if minmax:
            flat = a.reshape(-1, per)
            acc["min"] = [float(x) for x in flat.min(axis=0)]
            acc["max"] = [float(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def data(self) -> bytes:
        return b"".join(self.chunks)


def capture_to_gltf(
    local_rot: torch.Tensor,
    trans: torch.Tensor,
    offsets: torch.Tensor,
    fps: float,
    mesh: SkinnedMesh | None = None,
    meta: dict | None = None,
) -> tuple[dict, bytes]:
    """The glTF JSON document and its binary buffer of a capture: SMPL-24 local rotations
    (N, 24, 3, 3), pelvis positions (N, 3) m, rest ``offsets`` (24, 3) m, at ``fps``; ``mesh``
    (in the bind pose of :func:`bind_joints`) is skinned to the joints when given."""
    local_rot = torch.as_tensor(local_rot).double()
    trans_np = torch.as_tensor(trans).double().numpy()
    off = torch.as_tensor(offsets).double().numpy()
    n = local_rot.shape[0]
    if n < 1 or not fps > 0:
        raise ValueError(f"a glTF animation needs at least one frame and fps > 0 (got {n}, {fps})")
    buf = _Buffer()

    kids = [[c for c in range(NUM_JOINTS) if PARENTS[c] == j] for j in range(NUM_JOINTS)]
    nodes: list[dict] = []
    for j in range(NUM_JOINTS):
        node: dict = {"name": JOINT_NAMES[j]}
        t = trans_np[0] if j == 0 else off[j]
        node["translation"] = [float(x) for x in t]
        if kids[j]:
            node["children"] = kids[j]
        nodes.append(node)

    bind = bind_joints(off, trans_np[0])
    ibm = np.tile(np.eye(4), (NUM_JOINTS, 1, 1))
    ibm[:, :3, 3] = -bind
    # glTF matrices are column-major: the transpose's rows, flattened.
    ibm_acc = buf.add(np.transpose(ibm, (0, 2, 1)).astype(np.float32), mat4=True)
    skin = {"name": "smpl24", "joints": list(range(NUM_JOINTS)), "skeleton": 0,
            "inverseBindMatrices": ibm_acc}

    times = (np.arange(n, dtype=np.float64) / float(fps)).astype(np.float32)
    t_acc = buf.add(times, minmax=True)
    wxyz = matrix_to_quat(local_rot).numpy()  # (N, 24, 4), w >= 0
    q = _continuous(wxyz[..., [1, 2, 3, 0]])
    q = (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)
    samplers, channels = [], []
    for j in range(NUM_JOINTS):
        samplers.append({"input": t_acc, "output": buf.add(q[:, j]), "interpolation": "LINEAR"})
        channels.append({"sampler": j, "target": {"node": j, "path": "rotation"}})
    root = buf.add(trans_np.astype(np.float32))
    samplers.append({"input": t_acc, "output": root, "interpolation": "LINEAR"})
    channels.append({"sampler": NUM_JOINTS, "target": {"node": 0, "path": "translation"}})

    scene_nodes = [0]
    mesh_doc: dict = {}
    if mesh is not None:
        v = np.asarray(mesh.vertices, dtype=np.float32)
        faces = np.asarray(mesh.faces).reshape(-1)
        index_type = np.uint16 if len(v) <= 65535 else np.uint32
        attributes = {
            "POSITION": buf.add(v, _ARRAY_BUFFER, minmax=True),
            "NORMAL": buf.add(vertex_normals(v, mesh.faces).astype(np.float32), _ARRAY_BUFFER),
            "JOINTS_0": buf.add(np.asarray(mesh.joints, dtype=np.uint8), _ARRAY_BUFFER),
            "WEIGHTS_0": buf.add(np.asarray(mesh.weights, dtype=np.float32), _ARRAY_BUFFER),
        }
        indices = buf.add(faces.astype(index_type), _ELEMENT_ARRAY_BUFFER)
        mesh_doc["meshes"] = [{"name": "body", "primitives": [
            {"attributes": attributes, "indices": indices, "material": 0, "mode": 4}]}]
        mesh_doc["materials"] = [{"name": "skin", "doubleSided": True, "pbrMetallicRoughness": {
            "baseColorFactor": [0.80, 0.62, 0.52, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}]
        nodes.append({"name": "body", "mesh": 0, "skin": 0})
        scene_nodes.append(len(nodes) - 1)

    data = buf.data()
    extras = {"format": GLTF_FORMAT, "version": GLTF_VERSION, "fps": float(fps), "frames": int(n),
              "mesh": mesh is not None, "meta": meta or {}}  # fmt: skip
    doc = {
        "asset": {"version": "2.0", "generator": "diffcap", "extras": extras},
        "scene": 0,
        "scenes": [{"name": "capture", "nodes": scene_nodes}],
        "nodes": nodes,
        "skins": [skin],
        "animations": [{"name": "capture", "samplers": samplers, "channels": channels}],
        **mesh_doc,
        "accessors": buf.accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": len(data)}],
    }
    return doc, data


def bind_joints(offsets: np.ndarray, pelvis: np.ndarray) -> np.ndarray:
    """The bind-pose joints (24, 3) m: the T-pose of ``offsets`` with its pelvis at ``pelvis``."""
    off = torch.as_tensor(np.asarray(offsets), dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(NUM_JOINTS, 3, 3)
    return forward_kinematics(eye, off)[1].numpy() + np.asarray(pelvis, dtype=np.float64)


def glb_bytes(doc: dict, data: bytes) -> bytes:
    """A binary glTF: the 12-byte header, the JSON chunk (space-padded) and the BIN chunk
    (zero-padded), each chunk 4-byte aligned."""
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * ((-len(text)) % 4)
    data += b"\x00" * ((-len(data)) % 4)
    total = 12 + 8 + len(text) + 8 + len(data)
    return b"".join([
        struct.pack("<4sII", GLB_MAGIC, 2, total),
        struct.pack("<I4s", len(text), GLB_JSON), text,
        struct.pack("<I4s", len(data), GLB_BIN), data,
    ])  # fmt: skip


def gltf_text(doc: dict, data: bytes) -> bytes:
    """A ``.gltf`` file: the JSON with the buffer embedded as a base64 data URI."""
    doc = dict(doc)
    uri = "data:application/octet-stream;base64," + base64.b64encode(data).decode("ascii")
    doc["buffers"] = [{"byteLength": len(data), "uri": uri}]
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")


def export_gltf(
    path: str | Path,
    local_rot: torch.Tensor,
    trans: torch.Tensor,
    offsets: torch.Tensor,
    fps: float,
    smpl: SmplModel | None = None,
    meta: dict | None = None,
) -> Path:
    """Write a capture as ``.glb`` or ``.gltf`` (by the suffix of ``path``), atomically; with
    ``smpl`` its template mesh is skinned to the capture's bones (see the module docstring)."""
    path = Path(path)
    mesh = None
    if smpl is not None:
        pelvis = torch.as_tensor(trans)[0].double().numpy()
        mesh = smpl_bind_mesh(smpl, bind_joints(torch.as_tensor(offsets).double().numpy(), pelvis))
    doc, data = capture_to_gltf(local_rot, trans, offsets, fps, mesh=mesh, meta=meta)
    blob = glb_bytes(doc, data) if path.suffix.lower() == ".glb" else gltf_text(doc, data)
    return write_bytes_atomic(path, blob)
