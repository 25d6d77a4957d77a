import os
import pickle
import sys
import types

import numpy as np
import pytest
import torch

from diffcap import geometry as g
from diffcap.body import forward_kinematics
from diffcap.body.smpl import IMU_VERTEX_IDS, MEDIAPIPE33_VERTEX_IDS, SmplModel, synthetic_smpl_arrays
from diffcap.errors import InputError
from diffcap.indices import LANDMARK_JOINTS, MEDIAPIPE_NAMES, PARENTS

NV = 200


@pytest.fixture(scope="module")
def arrays() -> dict[str, np.ndarray]:
    return synthetic_smpl_arrays(num_vertices=NV, num_betas=10, seed=1)


def dump_chumpy_pickle(arrays: dict, path, sparse_regressor: bool = True, protocol: int = 2) -> None:
    """Write ``arrays`` as the original SMPL files are: chumpy ``Ch`` wrappers, sparse regressor.

    A throwaway ``chumpy.ch.Ch`` exists only while dumping, so the file names the real class
    path and the loader must cope without chumpy installed.
    """
    ch_module = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x

        def __getstate__(self):  # chumpy keeps the value under 'x' next to bookkeeping
            return {"x": self.x, "_dirty_vars": set(), "_itr": None, "_depends_on_deps": {}}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch_module.Ch = Ch
    package = types.ModuleType("chumpy")
    package.ch = ch_module
    data = {k: Ch(v) for k, v in arrays.items() if k in ("v_template", "shapedirs", "weights")}
    data |= {k: v for k, v in arrays.items() if k not in data}
    data["bs_style"] = "lbs"
    if sparse_regressor:
        sparse = pytest.importorskip("scipy.sparse")
        data["J_regressor"] = sparse.csc_matrix(arrays["J_regressor"])
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "chumpy", package)
        mp.setitem(sys.modules, "chumpy.ch", ch_module)
        with open(path, "wb") as f:
            pickle.dump(data, f, protocol=protocol)


@pytest.fixture(scope="module")
def model_files(arrays, tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("smpl")
    np.savez(d / "plain.npz", **arrays)
    dump_chumpy_pickle(arrays, d / "chumpy.pkl")
    return {"npz": str(d / "plain.npz"), "pkl": str(d / "chumpy.pkl")}


@pytest.fixture(scope="module")
def model(model_files) -> SmplModel:
    return SmplModel.load(model_files["npz"], dtype=torch.float64)


def random_pose(n: int, seed: int = 0, scale: float = 0.5) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return g.axis_angle_to_matrix(scale * torch.randn(n, 24, 3, generator=gen, dtype=torch.float64))


def reference_lbs(arrays: dict, local_rot: np.ndarray, betas: np.ndarray, trans: np.ndarray):
    """SMPL written out plainly, one joint and one frame at a time."""
    v_shaped = arrays["v_template"] + arrays["shapedirs"] @ betas
    J = arrays["J_regressor"] @ v_shaped
    feat = (local_rot[1:] - np.eye(3)).reshape(-1)
    v_posed = v_shaped + arrays["posedirs"] @ feat
    world = [None] * 24
    for j in range(24):
        local = np.eye(4)
        local[:3, :3] = local_rot[j]
        local[:3, 3] = J[j] - (J[PARENTS[j]] if j else 0)
        world[j] = local if j == 0 else world[PARENTS[j]] @ local
    skin = []
    for j in range(24):
        undo_rest = np.eye(4)
        undo_rest[:3, 3] = -J[j]
        skin.append(world[j] @ undo_rest)
    verts = np.zeros_like(v_posed)
    for i in range(len(v_posed)):
        T = sum(arrays["weights"][i, j] * skin[j] for j in range(24))
        verts[i] = (T @ np.append(v_posed[i], 1.0))[:3]
    joints = np.stack([w[:3, 3] for w in world])
    return joints + trans, verts + trans


def test_npz_and_chumpy_pickle_load_identically(model_files):
    a = SmplModel.load(model_files["npz"], dtype=torch.float64)
    b = SmplModel.load(model_files["pkl"], dtype=torch.float64)
    for name in ("v_template", "shapedirs", "posedirs", "j_regressor", "weights", "faces"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_protocol_0_chumpy_pickle_loads(arrays, tmp_path, model):
    dump_chumpy_pickle(arrays, tmp_path / "old.pkl", sparse_regressor=False, protocol=0)
    old = SmplModel.load(tmp_path / "old.pkl", dtype=torch.float64)
    assert torch.equal(old.shapedirs, model.shapedirs) and torch.equal(old.weights, model.weights)


def test_npz_with_sparse_regressor_object_and_transposed_posedirs(arrays, tmp_path, model):
    sparse = pytest.importorskip("scipy.sparse")
    other = dict(arrays)
    other["J_regressor"] = np.array(sparse.csr_matrix(arrays["J_regressor"]), dtype=object)
    other["posedirs"] = arrays["posedirs"].reshape(NV * 3, -1).T  # smplx's (207, 3V) layout
    np.savez(tmp_path / "object.npz", **other)
    loaded = SmplModel.load(tmp_path / "object.npz", dtype=torch.float64)
    assert torch.equal(loaded.j_regressor, model.j_regressor)
    assert torch.equal(loaded.posedirs, model.posedirs)


@pytest.mark.parametrize("kind", ["csc_matrix", "csr_matrix", "coo_matrix"])
def test_sparse_regressors_densify_like_scipy(arrays, kind, tmp_path, model):
    sparse = pytest.importorskip("scipy.sparse")
    data = dict(arrays, J_regressor=getattr(sparse, kind)(arrays["J_regressor"]))
    with open(tmp_path / "m.pkl", "wb") as f:
        pickle.dump(data, f)
    loaded = SmplModel.load(tmp_path / "m.pkl", dtype=torch.float64)
    assert torch.allclose(loaded.j_regressor, model.j_regressor, atol=1e-15)


def test_identity_pose_zero_betas_gives_template(model, arrays):
    eye = torch.eye(3, dtype=torch.float64).expand(2, 24, 3, 3)
    joints, verts = model.forward(eye)
    assert torch.allclose(verts, torch.as_tensor(arrays["v_template"]).expand(2, NV, 3), atol=1e-12)
    rest = torch.as_tensor(arrays["J_regressor"] @ arrays["v_template"])
    assert torch.allclose(joints, rest.expand(2, 24, 3), atol=1e-12)


def test_forward_matches_plain_reference(model, arrays):
    pose = random_pose(3, seed=2)
    betas = torch.randn(10, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    trans = torch.tensor([0.3, -0.2, 1.5], dtype=torch.float64)
    joints, verts = model.forward(pose, betas, trans)
    for t in range(3):
        rj, rv = reference_lbs(arrays, pose[t].numpy(), betas.numpy(), trans.numpy())
        assert np.allclose(joints[t].numpy(), rj, atol=1e-10)
        assert np.allclose(verts[t].numpy(), rv, atol=1e-10)


def test_vertex_subset_equals_full_rows(model):
    pose = random_pose(4, seed=4)
    betas = torch.linspace(-1, 1, 10, dtype=torch.float64)
    ids = [5, 199, 17, 0, 17]
    j_full, v_full = model.forward(pose, betas, vertex_ids=None)
    j_sub, v_sub = model.forward(pose, betas, vertex_ids=ids)
    assert torch.allclose(v_sub, v_full[:, ids], atol=1e-6)
    assert torch.equal(j_sub, j_full)
    assert model.forward(pose, betas, vertex_ids=[])[1].shape == (4, 0, 3)


def test_float32_model_runs_float64_input_and_pelvis_placement(model_files):
    m32 = SmplModel.load(model_files["pkl"])
    pose = random_pose(2, seed=5)
    pelvis = torch.tensor([[1.0, 2.0, 3.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    joints, verts = m32.forward(pose, pelvis=pelvis, vertex_ids=[1, 2])
    assert joints.dtype == torch.float64 and verts.shape == (2, 2, 3)
    assert torch.allclose(joints[:, 0], pelvis, atol=1e-6)


def test_shape_offsets_skeleton_reproduces_smpl_joints(model):
    betas = torch.linspace(0.5, -0.5, 10, dtype=torch.float64)
    pose = random_pose(3, seed=6)
    trans = torch.tensor([0.1, 0.9, -0.4], dtype=torch.float64)
    joints, _ = model.forward(pose, betas, trans, vertex_ids=[])
    sk = model.shape_offsets(betas)
    pelvis = trans + model.rest_joints(betas)[0]
    _, fk = forward_kinematics(pose, sk.offsets.double(), pelvis)
    assert torch.allclose(fk, joints, atol=1e-6)


def test_short_and_long_betas_are_padded_or_truncated(model):
    pose = random_pose(1, seed=7)
    b16 = torch.zeros(16, dtype=torch.float64)
    b16[:3] = torch.tensor([0.4, -0.3, 0.2])
    assert torch.allclose(model.forward(pose, b16)[1], model.forward(pose, b16[:3])[1])


def test_refuses_code_in_pickles(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned > " + str(tmp_path / "pwned"),))

    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump({"v_template": Evil()}, f, protocol=2)
    with pytest.raises(InputError, match="refusing to unpickle .*system") as err:
        SmplModel.load(tmp_path / "evil.pkl")
    assert "evil.pkl" in str(err.value)
    assert not (tmp_path / "pwned").exists()
    np.savez(tmp_path / "evil.npz", v_template=np.array(Evil(), dtype=object))
    with pytest.raises(InputError, match="refusing"):
        SmplModel.load(tmp_path / "evil.npz")
    assert not (tmp_path / "pwned").exists()


def test_bad_model_files_name_the_problem(arrays, tmp_path):
    missing = {k: v for k, v in arrays.items() if k != "weights"}
    np.savez(tmp_path / "missing.npz", **missing)
    with pytest.raises(InputError, match="missing.npz: missing key 'weights'"):
        SmplModel.load(tmp_path / "missing.npz")
    tree = dict(arrays, kintree_table=np.array([[0] * 24, list(range(24))]))
    np.savez(tmp_path / "tree.npz", **tree)
    with pytest.raises(InputError, match="kintree_table"):
        SmplModel.load(tmp_path / "tree.npz")
    with pytest.raises(InputError, match="not found"):
        SmplModel.load(tmp_path / "nowhere.pkl")


def test_site_constants_are_consistent():
    assert len(IMU_VERTEX_IDS) == 6 and len(MEDIAPIPE33_VERTEX_IDS) == 33 == len(MEDIAPIPE_NAMES)
    assert len(set(MEDIAPIPE33_VERTEX_IDS)) == 33 and max(MEDIAPIPE33_VERTEX_IDS) < 6890
    assert MEDIAPIPE_NAMES[MEDIAPIPE33_VERTEX_IDS.index(332)] == "nose"
    replaced = {MEDIAPIPE_NAMES[i].split("_", 1)[1] for i in LANDMARK_JOINTS}
    assert replaced == {"shoulder", "elbow", "wrist", "hip", "knee", "ankle"}


def test_full_size_synthetic_model_puts_sites_on_their_limbs():
    m = SmplModel.from_arrays(synthetic_smpl_arrays(), dtype=torch.float64)
    rest = m.rest_joints()
    left_forearm = m.v_template[IMU_VERTEX_IDS[0]]
    assert (left_forearm - rest[18]).norm() < 0.15
    assert m.forward(random_pose(2), vertex_ids=IMU_VERTEX_IDS)[1].shape == (2, 6, 3)
