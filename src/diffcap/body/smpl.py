"""The SMPL body model, loaded from the user's own licensed file, and its mesh sites.

Frames and units: the SMPL model frame is the rest frame of the template (Y up, facing +Z,
subject's left along +X, metres), the same axes as :mod:`diffcap.body.skeleton`. ``trans`` is
the SMPL translation: the pelvis joint sits at ``trans + J_rest[0]``, not at ``trans``.

Files: ``.npz`` (``v_template``, ``shapedirs``, ``posedirs``, ``J_regressor``, ``weights``,
``kintree_table``, ``f``) or the original chumpy ``.pkl``. Neither chumpy nor scipy is needed:
both formats go through :func:`restricted_load`, which builds numpy arrays only and refuses any
other class, so a model file cannot run code.
"""

from __future__ import annotations

import _compat_pickle
import importlib
import pickle
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from diffcap.body.skeleton import Skeleton, forward_kinematics
from diffcap.errors import InputError
from diffcap.indices import IMU_JOINTS, NUM_JOINTS, PARENTS

#: Vertices under the six IMUs, in :data:`~diffcap.indices.IMU_NAMES` order (TransPose / PIP /
#: RobustCap ``vi_mask``; their joints, ``ji_mask``, are :data:`~diffcap.indices.IMU_JOINTS`).
IMU_VERTEX_IDS: tuple[int, ...] = (1961, 5424, 1176, 4662, 411, 3021)

#: One SMPL vertex per MediaPipe landmark, in :data:`~diffcap.indices.MEDIAPIPE_NAMES` order: the authors'
#: own list (RobustCap ``config.mp_mask``, MIT), which the DiffCap synthetic data used. It agrees
#: with the SMPL-X project's OpenPose/COCO vertex table where both name a point (nose 332, left
#: eye 2800, ears 583/4071, pinky 2673/6133, index 2319/5782, thumb 2746/6191, heels 3387/6787,
#: small toes 3226/6624 as foot index). Kept as published although it lists 6260 (SMPL-X's
#: right-eye centre) as right_eye_inner, so that our keypoints match the official ones.
#: The official synthesis takes the 12 limb landmarks from SMPL joints instead of these vertices
#: (:data:`~diffcap.indices.LANDMARK_JOINTS`).
MEDIAPIPE33_VERTEX_IDS: tuple[int, ...] = (
    332, 2809, 2800, 455, 6260, 3634, 3621, 583, 4071, 45, 3557, 1873, 4123, 1652, 5177, 2235,
    5670, 2673, 6133, 2319, 5782, 2746, 6191, 3138, 6528, 1176, 4662, 3381, 6727, 3387, 6787,
    3226, 6624,
)  # fmt: skip
#: Rest pelvis joint of the SMPL neutral template with zero betas (metres, model frame), used to
#: turn an SMPL translation into a pelvis position when no model file is given.
NEUTRAL_REST_PELVIS: tuple[float, float, float] = (0.001, -0.211, 0.028)

NUM_POSE_FEATURES = 9 * (NUM_JOINTS - 1)

_NUMPY_NAMES = {"ndarray", "dtype", "_reconstruct", "scalar", "_frombuffer"}
_NUMPY_MODULES = {"numpy", "numpy.core.multiarray", "numpy.core.numeric"}
_PLAIN_GLOBALS = {
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "object"),
    ("builtins", "slice"), ("copyreg", "_reconstructor"), ("_codecs", "encode"),
}  # fmt: skip
_SPARSE_KINDS = ("csc", "csr", "coo")
MAX_DENSE = 10_000_000
"""Most entries a sparse matrix of a body model may have once dense (SMPL's: 165,360)."""


class PickledObject:
    """Stand-in for a chumpy or scipy.sparse object: keeps the pickled state, runs nothing."""

    source = "?"

    def __setstate__(self, state: Any) -> None:
        self.state = state


_STAND_INS: dict[str, type[PickledObject]] = {}


def _stand_in(module: str, name: str) -> type[PickledObject]:
    key = f"{module}.{name}"
    if key not in _STAND_INS:
        _STAND_INS[key] = type(name, (PickledObject,), {"source": key})
    return _STAND_INS[key]


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: IO[bytes], where: str, model_classes: bool):
        super().__init__(file, encoding="latin1")
        self.where = where
        self.model_classes = model_classes

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 pickles (SMPL, 3DPW) name __builtin__ / copy_reg; map them as pickle would.
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        canon = module.replace("numpy._core", "numpy.core")
        if canon in _NUMPY_MODULES and name in _NUMPY_NAMES:
            for mod in (module, canon, canon.replace("numpy.core", "numpy._core")):
                try:
                    return getattr(importlib.import_module(mod), name)
                except (ImportError, AttributeError):
                    continue
        if (module, name) in _PLAIN_GLOBALS:
            return super().find_class(module, name)
        if self.model_classes and (
            module.split(".")[0] == "chumpy"
            or (module.startswith("scipy.sparse") and name[:3] in _SPARSE_KINDS)
        ):
            return _stand_in(module, name)
        raise InputError(self.where, f"refusing to unpickle {module}.{name} (not model data)")


def restricted_load(file: IO[bytes], where: str | Path, *, model_classes: bool = False) -> Any:
    """Unpickle numpy data only (latin1, so Python 2 pickles load); ``model_classes`` also
    admits chumpy and scipy.sparse objects as :class:`PickledObject` stand-ins."""
    try:
        return _RestrictedUnpickler(file, str(where), model_classes).load()
    except InputError:
        raise
    except Exception as e:  # a truncated or foreign file: say so with the file's name
        raise InputError(where, f"cannot unpickle: {type(e).__name__}: {e}") from e


def _dense_sparse(obj: PickledObject, where: str, key: str) -> np.ndarray:
    s = obj.state if isinstance(obj.state, dict) else {}
    shape = tuple(int(n) for n in s.get("_shape", s.get("shape", ())))
    kind = type(obj).__name__[:3]
    if len(shape) != 2 or min(shape) < 1:
        raise InputError(where, f"{key}: sparse matrix {obj.source} has no 2D shape")
    if shape[0] * shape[1] > MAX_DENSE:  # SMPL's largest, the joint regressor, is 24 x 6890
        raise InputError(where, f"{key}: sparse matrix claims {shape[0]} x {shape[1]}, "
                         f"more than a body model's {MAX_DENSE:.0e} entries")
    try:
        if kind == "coo":
            rows, cols = s["coords"] if "coords" in s else (s["row"], s["col"])
        else:
            ptr = np.asarray(s["indptr"], dtype=np.int64)
            outer = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
            rows, cols = (s["indices"], outer) if kind == "csc" else (outer, s["indices"])
        dense = np.zeros(shape, dtype=np.float64)
        np.add.at(dense, (np.asarray(rows), np.asarray(cols)), np.asarray(s["data"], dtype=np.float64))
    except (KeyError, ValueError, TypeError, IndexError) as e:
        problem = f"{key}: sparse matrix {obj.source} is malformed ({type(e).__name__}: {e})"
        raise InputError(where, problem[:300]) from None
    return dense


def _to_array(value: Any, where: str, key: str, depth: int = 0) -> np.ndarray:
    """Numpy array from a loaded value: arrays, 0-d object arrays, chumpy ``Ch`` or sparse."""
    if depth > 8:  # chumpy wraps an array once or twice; a cycle would never end
        raise InputError(where, f"{key}: chumpy objects nested more than 8 deep (a cycle?)")
    if isinstance(value, np.ndarray) and value.dtype == object and value.ndim == 0:
        value = value.item()
    if isinstance(value, PickledObject):
        if type(value).__name__[:3] in _SPARSE_KINDS and value.source.startswith("scipy"):
            return _dense_sparse(value, where, key)
        state = value.state if isinstance(value.state, dict) else {}
        if "x" not in state:
            raise InputError(
                where,
                f"{key}: chumpy expression {value.source} holds no array 'x'; "
                "re-save the model as .npz with plain arrays",
            )
        return _to_array(state["x"], where, key, depth + 1)
    return np.asarray(value)


def _read_npz(path: Path) -> dict[str, Any]:
    """``np.load`` without ``allow_pickle``: object members go through :func:`restricted_load`."""
    header_readers = {
        (1, 0): np.lib.format.read_array_header_1_0,
        (2, 0): np.lib.format.read_array_header_2_0,
    }
    out: dict[str, Any] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for member in zf.namelist():
                key = member.removesuffix(".npy")
                with zf.open(member) as f:
                    version = np.lib.format.read_magic(f)
                    if version not in header_readers:
                        raise InputError(path, f"'{key}': unsupported .npy version {version}")
                    if header_readers[version](f)[2].hasobject:
                        out[key] = restricted_load(f, path, model_classes=True)
                        continue
                with zf.open(member) as f:
                    out[key] = np.lib.format.read_array(f, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(path, f"cannot read as .npz: {e}") from e
    return out


@dataclass(frozen=True)
class SmplModel:
    """SMPL with the joint regressor folded into shape space (``j_template``, ``j_shapedirs``)."""

    v_template: Float[Tensor, "verts 3"]
    shapedirs: Float[Tensor, "verts 3 betas"]
    #: Pose blend shapes over the 207 entries of ``(R_local[1:] - I)``, row-major.
    posedirs: Float[Tensor, "verts 3 207"]
    j_regressor: Float[Tensor, "joints verts"]
    weights: Float[Tensor, "verts joints"]
    faces: Int[Tensor, "faces 3"]
    j_template: Float[Tensor, "joints 3"]
    j_shapedirs: Float[Tensor, "joints 3 betas"]

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[-1]

    @staticmethod
    def load(path: str | Path, dtype: torch.dtype = torch.float32) -> SmplModel:
        """Read a user's SMPL ``.npz`` or chumpy ``.pkl`` (never shipped with DiffCap)."""
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "SMPL model file not found")
        if path.suffix == ".npz":
            data = _read_npz(path)
        elif path.suffix == ".pkl":
            with open(path, "rb") as f:
                data = restricted_load(f, path, model_classes=True)
        else:
            raise InputError(path, "SMPL model must be .npz or .pkl")
        if not isinstance(data, Mapping):
            raise InputError(path, f"expected a dict of arrays, found {type(data).__name__}")
        return SmplModel.from_arrays(data, where=str(path), dtype=dtype)

    @staticmethod
    def from_arrays(
        data: Mapping[str, Any], where: str = "<arrays>", dtype: torch.dtype = torch.float32
    ) -> SmplModel:
        """Validate and convert SMPL arrays; ``posedirs`` may be (V,3,207), (207,3V) or (3V,207)."""

        def get(key: str) -> np.ndarray:
            if key not in data:
                raise InputError(where, f"missing key '{key}'")
            return _to_array(data[key], where, key).astype(np.float64)

        v = get("v_template")
        n = v.shape[0]
        if v.ndim != 2 or v.shape[1] != 3:
            raise InputError(where, f"'v_template' has shape {v.shape}, expected (V, 3)")
        expect = {"shapedirs": (n, 3, None), "J_regressor": (NUM_JOINTS, n), "weights": (n, NUM_JOINTS)}
        arr = {"v_template": v} | {k: get(k) for k in expect}
        for key, want in expect.items():
            got = arr[key].shape
            if len(got) != len(want) or any(w not in (None, g) for w, g in zip(want, got, strict=True)):
                want_s = str(want).replace("None", "betas")
                raise InputError(where, f"'{key}' has shape {got}, expected {want_s}")
        pd = get("posedirs")
        if pd.shape == (NUM_POSE_FEATURES, 3 * n):
            pd = pd.T
        pd = pd.reshape(n, 3, NUM_POSE_FEATURES) if pd.size == n * 3 * NUM_POSE_FEATURES else pd
        if pd.shape != (n, 3, NUM_POSE_FEATURES):
            raise InputError(where, f"'posedirs' has shape {pd.shape}, expected ({n}, 3, 207)")
        parents = get("kintree_table").astype(np.int64)[0]
        if [int(p) for p in parents[1:]] != list(PARENTS[1:]):
            raise InputError(where, "'kintree_table' is not the SMPL-24 tree (SMPL-H/X unsupported)")
        t = {k: torch.as_tensor(a, dtype=dtype) for k, a in arr.items()}
        return SmplModel(
            v_template=t["v_template"],
            shapedirs=t["shapedirs"],
            posedirs=torch.as_tensor(pd, dtype=dtype),
            j_regressor=t["J_regressor"],
            weights=t["weights"],
            faces=torch.as_tensor(get("f").astype(np.int64)),
            j_template=t["J_regressor"] @ t["v_template"],
            j_shapedirs=torch.einsum("jv,vcb->jcb", t["J_regressor"], t["shapedirs"]),
        )

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> SmplModel:
        """A copy with floating tensors in ``dtype`` and everything on ``device``."""
        moved = {}
        for f in fields(self):
            x = getattr(self, f.name)
            moved[f.name] = x.to(device=device, dtype=dtype if x.is_floating_point() else None)
        return SmplModel(**moved)

    def _betas(self, betas: Tensor | None, like: Tensor) -> Float[Tensor, "*#batch betas"]:
        """First ``num_betas`` coefficients, zero-padded (AMASS files carry 16, SMPL uses 10)."""
        b = torch.zeros(self.num_betas) if betas is None else torch.as_tensor(betas)
        b = b.to(like)[..., : self.num_betas]
        return torch.nn.functional.pad(b, (0, self.num_betas - b.shape[-1]))

    def rest_joints(self, betas: Tensor | None = None) -> Float[Tensor, "*#batch joints 3"]:
        """Rest joint positions ``J_regressor (v_template + shapedirs betas)``, model frame, m."""
        b = self._betas(betas, self.j_template)
        return self.j_template + torch.einsum("jcb,...b->...jc", self.j_shapedirs, b)

    def shape_offsets(self, betas: Tensor | None = None) -> Skeleton:
        """The subject's rest skeleton: ``J[j] - J[parent(j)]`` (metres), root offset zero."""
        J = self.rest_joints(betas)
        offsets = J - J[[max(p, 0) for p in PARENTS]]
        return Skeleton(offsets.to(torch.float32))

    def forward(
        self,
        local_rot: Float[Tensor, "*batch joints 3 3"],
        betas: Float[Tensor, "*#batch betas"] | None = None,
        trans: Float[Tensor, "*#batch 3"] | None = None,
        vertex_ids: Sequence[int] | None = None,
        *,
        pelvis: Float[Tensor, "*#batch 3"] | None = None,
    ) -> tuple[Float[Tensor, "*batch joints 3"], Float[Tensor, "*batch verts 3"]]:
        """Posed joints and vertices (world = the frame of the root rotation, metres).

        Linear blend skinning with shape and pose blend shapes, evaluated only on ``vertex_ids``
        (all vertices when ``None``; ``[]`` for joints alone). Place the body either by the SMPL
        ``trans`` or by the world ``pelvis`` position (``MotionSequence.trans``), not both.
        """
        if trans is not None and pelvis is not None:
            raise ValueError("give either the SMPL trans or the pelvis position, not both")
        dt, dev = local_rot.dtype, local_rot.device

        def cast(x: Tensor) -> Tensor:
            return x.to(device=dev, dtype=dt)

        b = self._betas(betas, local_rot)
        J = cast(self.j_template) + torch.einsum("jcb,...b->...jc", cast(self.j_shapedirs), b)
        offsets = torch.cat([0 * J[..., :1, :], J[..., 1:, :] - J[..., list(PARENTS[1:]), :]], dim=-2)
        glob, joints = forward_kinematics(local_rot, offsets, J[..., 0, :])
        shift = pelvis - J[..., 0, :] if pelvis is not None else trans
        # Skinning transform of joint j: x -> G_j (x - J_j) + p_j.
        skin_t = joints - (glob @ J[..., None])[..., 0]
        rows = [self.v_template, self.shapedirs, self.posedirs, self.weights]
        if vertex_ids is not None:
            ids = torch.as_tensor(list(vertex_ids), dtype=torch.long, device=self.v_template.device)
            rows = [x[ids] for x in rows]
        v0, sd, pd, w = (cast(x) for x in rows)
        eye = torch.eye(3, dtype=local_rot.dtype, device=local_rot.device)
        pose_feat = (local_rot[..., 1:, :, :] - eye).flatten(-3)
        v_posed = v0 + torch.einsum("vcb,...b->...vc", sd, b) + torch.einsum("vcp,...p->...vc", pd, pose_feat)
        rot = torch.einsum("vj,...jab->...vab", w, glob)
        verts = (rot @ v_posed[..., None])[..., 0] + torch.einsum("vj,...ja->...va", w, skin_t)
        if shift is not None:
            joints = joints + shift[..., None, :]
            verts = verts + shift[..., None, :]
        return joints, verts


def synthetic_smpl_arrays(
    num_vertices: int = 6890, num_betas: int = 10, seed: int = 0
) -> dict[str, np.ndarray]:
    """A random SMPL-like model (not a body shape) for tests and demos without the licensed file.

    Vertices cluster around the SMPL neutral rest joints, each skinned mostly to its own joint;
    with the default 6890 vertices the IMU and MediaPipe sites sit on the right limbs.
    """
    if num_vertices < NUM_JOINTS:
        raise ValueError("a synthetic SMPL model needs at least one vertex per joint")
    rng = np.random.default_rng(seed)
    rest = Skeleton.smpl_neutral().rest_joints().double().numpy() + np.array(NEUTRAL_REST_PELVIS)
    bone = rng.integers(0, NUM_JOINTS, num_vertices)
    bone[:NUM_JOINTS] = np.arange(NUM_JOINTS)
    mp_bones = [15] * 11 + [16, 17, 18, 19, 20, 21] + [22, 23] * 3 + [1, 2, 4, 5, 7, 8, 7, 8, 10, 11]
    for ids, bones in ((IMU_VERTEX_IDS, IMU_JOINTS), (MEDIAPIPE33_VERTEX_IDS, mp_bones)):
        for v, j in zip(ids, bones, strict=True):
            if v < num_vertices:
                bone[v] = j
    onehot = np.eye(NUM_JOINTS)[bone]
    weights = rng.random((num_vertices, NUM_JOINTS)) ** 8 + 3 * onehot
    regressor = rng.random((NUM_JOINTS, num_vertices)) * onehot.T
    kintree = np.array([[2**32 - 1, *PARENTS[1:]], list(range(NUM_JOINTS))], dtype=np.int64)
    return {
        "v_template": rest[bone] + 0.03 * rng.standard_normal((num_vertices, 3)),
        "shapedirs": 0.01 * rng.standard_normal((num_vertices, 3, num_betas)),
        "posedirs": 0.005 * rng.standard_normal((num_vertices, 3, NUM_POSE_FEATURES)),
        "J_regressor": regressor / regressor.sum(1, keepdims=True),
        "weights": weights / weights.sum(1, keepdims=True),
        "kintree_table": kintree,
        "f": rng.integers(0, num_vertices, (2 * num_vertices, 3)),
    }
