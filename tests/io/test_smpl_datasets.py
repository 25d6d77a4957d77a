import json
import os
import pickle

import numpy as np
import pytest
import torch

from diffcap import geometry as g
from diffcap.body.smpl import NEUTRAL_REST_PELVIS, SmplModel, synthetic_smpl_arrays
from diffcap.errors import InputError
from diffcap.io.aistpp import aistpp_camera_file, load_aistpp, load_aistpp_cameras
from diffcap.io.amass import AMASS_TO_Y_UP, load_amass
from diffcap.io.formats import load_motion_files
from diffcap.io.pw3d import load_3dpw
from diffcap.io.totalcapture import DIP_TO_LAB, load_totalcapture

C = torch.as_tensor(AMASS_TO_Y_UP)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("model") / "smpl_synthetic.npz"
    np.savez(path, **synthetic_smpl_arrays(num_vertices=120, num_betas=10, seed=3))
    return str(path)


@pytest.fixture(scope="module")
def model(model_path) -> SmplModel:
    return SmplModel.load(model_path, dtype=torch.float64)


def random_aa(n: int, joints: int = 24, seed: int = 0, scale: float = 0.3) -> np.ndarray:
    return scale * np.random.default_rng(seed).standard_normal((n, joints * 3))


def write_amass(path, n=41, fps=120.0, poses=None, trans=None, betas=None, **extra):
    rng = np.random.default_rng(1)
    np.savez(
        path,
        poses=random_aa(n, 52) if poses is None else poses,
        trans=rng.standard_normal((n, 3)) if trans is None else trans,
        betas=0.5 * rng.standard_normal(16) if betas is None else betas,
        mocap_framerate=np.array(fps),
        gender=np.array("female"),
        **extra,
    )
    return path


def smpl_world_joints(model, pose_aa, trans, betas, world=None) -> torch.Tensor:
    """The SMPL forward's joints in the source world, turned into ours by ``world``."""
    R = g.axis_angle_to_matrix(torch.as_tensor(pose_aa).reshape(len(pose_aa), 24, 3))
    joints, _ = model.forward(R, torch.as_tensor(betas), torch.as_tensor(trans), vertex_ids=[])
    return joints if world is None else joints @ world.T


@pytest.mark.parametrize(("fps", "frames"), [(120.0, 21), (60.0, 41), (59.0, 41), (30.0, 81), (100.0, 25)])
def test_amass_frame_rates_become_60(tmp_path, fps, frames):
    motion = load_amass(write_amass(tmp_path / "m.npz", n=41, fps=fps))
    assert motion.fps == 60.0 and len(motion) == frames
    assert motion.meta["source_fps"] == fps


def test_amass_z_up_translation_becomes_y_up(tmp_path):
    n = 5
    trans = np.zeros((n, 3))
    trans[:, 2] = np.linspace(0.0, 1.0, n)  # rising along AMASS +Z
    standing = np.zeros((n, 156))
    standing[:, 0] = np.pi / 2  # the Z-up datasets stand the Y-up SMPL body up by Rx(90)
    motion = load_amass(write_amass(tmp_path / "up.npz", n=n, fps=60, poses=standing, trans=trans))
    rise = motion.trans - motion.trans[0]
    assert torch.allclose(rise, torch.tensor([[0.0, s, 0.0] for s in trans[:, 2]]).float(), atol=1e-6)
    assert torch.allclose(motion.local_rot[:, 0], torch.eye(3).expand(n, 3, 3), atol=1e-6)
    assert motion.meta["mean_body_up"] == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)


def test_amass_pelvis_and_joints_match_smpl_forward(tmp_path, model):
    path = write_amass(tmp_path / "m.npz", n=41, fps=120.0)
    data = dict(np.load(path))
    motion = load_amass(path, model)
    assert motion.meta["shape_applied"] and len(motion) == 21
    smplh = data["poses"].reshape(-1, 52, 3)
    body = np.concatenate([smplh[:, :23], smplh[:, 37:38]], axis=1)  # right hand <- index1
    expect = smpl_world_joints(model, body[::2], data["trans"][::2], data["betas"], C)
    assert torch.allclose(motion.trans.double(), expect[:, 0], atol=1e-5)
    assert torch.allclose(motion.joints().double(), expect, atol=1e-5)
    assert torch.equal(motion.betas, torch.as_tensor(data["betas"], dtype=torch.float32))


def test_amass_without_model_assumes_neutral_pelvis(tmp_path):
    path = write_amass(tmp_path / "m.npz", n=3, fps=60.0)
    motion = load_amass(path)
    trans = np.load(path)["trans"]
    assert motion.meta["shape_applied"] is False
    assert "assumed" in motion.meta["rest_pelvis_source"]
    expect = (trans + np.array(NEUTRAL_REST_PELVIS)) @ AMASS_TO_Y_UP.T
    assert np.allclose(motion.trans.numpy(), expect, atol=1e-6)
    assert motion.meta["gender"] == "female"


def test_amass_bad_files_name_file_and_key(tmp_path):
    path = tmp_path / "broken.npz"
    np.savez(path, poses=random_aa(4), mocap_framerate=np.array(60.0), betas=np.zeros(10))
    with pytest.raises(InputError, match=r"broken\.npz: missing key 'trans'"):
        load_amass(path)
    write_amass(path, n=4, poses=np.zeros((4, 165)))
    with pytest.raises(InputError, match="key 'poses' has 165 values a frame"):
        load_amass(path)
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(InputError, match=r"text\.npz"):
        load_amass(tmp_path / "text.npz")


def write_aistpp(path, n=30, scaling=93.5):
    rng = np.random.default_rng(5)
    data = {
        "smpl_poses": random_aa(n, seed=6),
        "smpl_trans": scaling * rng.standard_normal((n, 3)),
        "smpl_scaling": np.array([scaling]),
        "smpl_loss": np.float64(1.25),
    }
    with open(path, "wb") as f:
        pickle.dump(data, f)
    return data


def test_aistpp_motion_scaled_to_metres_with_pelvis(tmp_path, model):
    data = write_aistpp(tmp_path / "gBR_sBM_cAll_d04_mBR0_ch01.pkl")
    motion = load_aistpp(tmp_path / "gBR_sBM_cAll_d04_mBR0_ch01.pkl", model)
    assert len(motion) == 30 and motion.fps == 60.0
    assert motion.meta["smpl_scaling"] == 93.5 and motion.meta["smpl_loss"] == 1.25
    trans = data["smpl_trans"] / 93.5
    expect = smpl_world_joints(model, data["smpl_poses"], trans, np.zeros(10))
    assert torch.allclose(motion.joints().double(), expect, atol=1e-5)


def test_aistpp_cameras_and_mapping(tmp_path):
    rvecs = np.random.default_rng(0).standard_normal((9, 3))
    views = [
        {
            "name": f"c0{i + 1}",
            "size": [1920, 1080],
            "matrix": [[1800.0, 0, 960], [0, 1800.0, 540], [0, 0, 1]],
            "distortions": [0.01, -0.02, 0, 0, 0],
            "rotation": rvecs[i].tolist(),
            "translation": [10.0 * i, 150.0, 500.0],
        }
        for i in range(9)
    ]
    (tmp_path / "cameras").mkdir()
    (tmp_path / "motions").mkdir()
    (tmp_path / "cameras" / "setting2.json").write_text(json.dumps(views))
    (tmp_path / "cameras" / "mapping.txt").write_text("gOther setting1\ngBR_x setting2\n")
    found = aistpp_camera_file(tmp_path / "motions" / "gBR_x.pkl")
    assert found == tmp_path / "cameras" / "setting2.json"
    rig = load_aistpp_cameras(found)
    assert rig.names[3] == "c04" and rig.K.shape == (9, 3, 3)
    assert torch.allclose(rig.t[2], torch.tensor([0.2, 1.5, 5.0]))
    expect_R = g.axis_angle_to_matrix(torch.as_tensor(rvecs)).float()
    assert torch.allclose(rig.R, expect_R, atol=1e-6)
    assert torch.allclose(load_aistpp_cameras(found, world_scale=93.5).t[2] * 93.5, rig.t[2] * 100)
    del views[4]["rotation"]
    (tmp_path / "bad.json").write_text(json.dumps(views))
    with pytest.raises(InputError, match=r"bad\.json: camera 4 lacks 'rotation'"):
        load_aistpp_cameras(tmp_path / "bad.json")


def write_3dpw(path, n=10, people=2, hi_rate=False):
    rng = np.random.default_rng(7)
    cam = np.tile(np.eye(4), (n, 1, 1))
    cam[:, :3, :3] = g.axis_angle_to_matrix(torch.as_tensor(0.1 * rng.standard_normal((n, 3)))).numpy()
    cam[:, :3, 3] = rng.standard_normal((n, 3))
    data = {
        "sequence": path.stem,
        "poses": [random_aa(n, seed=10 + p) for p in range(people)],
        "trans": [rng.standard_normal((n, 3)) for _ in range(people)],
        "betas": [rng.standard_normal(10) for _ in range(people)],
        "genders": ["m", "f"][:people],
        "cam_intrinsics": np.array([[1960.0, 0, 540], [0, 1969.0, 960], [0, 0, 1]]),
        "cam_poses": cam,
        "campose_valid": [np.arange(n) != 3 for _ in range(people)],
    }
    if hi_rate:
        data["poses_60Hz"] = [random_aa(2 * n, seed=20 + p) for p in range(people)]
        data["trans_60Hz"] = [rng.standard_normal((2 * n, 3)) for _ in range(people)]
    with open(path, "wb") as f:
        pickle.dump(data, f, protocol=2)
    return data


def test_3dpw_people_upsampled_with_camera_meta(tmp_path, model):
    data = write_3dpw(tmp_path / "courtyard_dancing_00.pkl")
    motions = load_3dpw(tmp_path / "courtyard_dancing_00.pkl", model)
    assert [m.name for m in motions] == ["courtyard_dancing_00_0", "courtyard_dancing_00_1"]
    m = motions[1]
    assert len(m) == 19 and m.fps == 60.0 and m.meta["gender"] == "f"
    expect = smpl_world_joints(model, data["poses"][1], data["trans"][1], data["betas"][1])
    assert torch.allclose(m.joints()[::2].double(), expect, atol=1e-5)  # even frames are originals
    cams = np.array(m.meta["cam_poses"])
    assert cams.shape == (19, 4, 4) and np.allclose(cams[::2], data["cam_poses"], atol=1e-6)
    assert np.allclose(cams[1, :3, 3], data["cam_poses"][:2, :3, 3].mean(0))
    assert m.meta["campose_valid"][6:8] == [False, False] and m.meta["cam_intrinsics"][0][0] == 1960


def test_3dpw_prefers_60hz_fits(tmp_path):
    data = write_3dpw(tmp_path / "seq.pkl", n=10, people=1, hi_rate=True)
    (m,) = load_3dpw(tmp_path / "seq.pkl")
    assert len(m) == 20 and m.meta["pose_rate_source"] == "poses_60Hz"
    expect = g.axis_angle_to_matrix(torch.as_tensor(data["poses_60Hz"][0]).reshape(20, 24, 3))
    assert torch.allclose(m.local_rot[:, 1:].double(), expect[:, 1:], atol=1e-6)
    assert len(m.meta["cam_poses"]) == 20


def test_3dpw_missing_key_and_code_refused(tmp_path):
    data = write_3dpw(tmp_path / "seq.pkl")
    del data["cam_poses"]
    with open(tmp_path / "seq.pkl", "wb") as f:
        pickle.dump(data, f)
    with pytest.raises(InputError, match=r"seq\.pkl: missing key 'cam_poses'"):
        load_3dpw(tmp_path / "seq.pkl")

    class Evil:
        def __reduce__(self):
            return (os.system, ("true",))

    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump({"poses": [Evil()]}, f)
    with pytest.raises(InputError, match="refusing to unpickle"):
        load_3dpw(tmp_path / "evil.pkl")


def write_totalcapture(path, n=12, quat=False, tran=True, extra_imu=0):
    rng = np.random.default_rng(9)
    ori = g.axis_angle_to_matrix(torch.as_tensor(rng.standard_normal((n + extra_imu, 6, 3))))
    data = {
        "ori": (g.matrix_to_quat(ori) if quat else ori).numpy(),
        "acc": rng.standard_normal((n + extra_imu, 6, 3)),
        "gt": random_aa(n, seed=11),
    }
    if tran:
        data["tran"] = rng.standard_normal((n, 3))
    with open(path, "wb") as f:
        pickle.dump(data, f, protocol=2)
    return data, ori


def test_totalcapture_real_imus_in_lab_order(tmp_path, model):
    data, ori = write_totalcapture(tmp_path / "s1_acting1.pkl", extra_imu=2)
    motion, imu = load_totalcapture(tmp_path / "s1_acting1.pkl", model)
    assert len(motion) == 12 and imu.ori.shape == (12, 6, 3, 3) and imu.acc.shape == (12, 6, 3)
    assert torch.allclose(imu.ori[:, 0], ori[:12, DIP_TO_LAB[0]].float())
    assert torch.allclose(imu.acc[:, 2].double(), torch.as_tensor(data["acc"][:12, 0]))
    assert torch.allclose(motion.trans.double(), torch.as_tensor(data["tran"]), atol=1e-6)
    assert motion.meta["trans_missing"] is False and motion.meta["frames_in_file"]["ori"] == 14
    write_totalcapture(tmp_path / "q.pkl", quat=True, extra_imu=2)
    _, imu_q = load_totalcapture(tmp_path / "q.pkl")
    assert torch.allclose(imu_q.ori, imu.ori, atol=1e-5)


def test_totalcapture_without_translation_and_yaw(tmp_path):
    write_totalcapture(tmp_path / "s2.pkl", tran=False)
    motion, imu = load_totalcapture(tmp_path / "s2.pkl")
    assert motion.meta["trans_missing"] and torch.equal(motion.trans, torch.zeros(12, 3))
    turned, imu_t = load_totalcapture(tmp_path / "s2.pkl", yaw_180=True)
    Y = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))
    assert torch.allclose(imu_t.ori, Y @ imu.ori, atol=1e-6)
    assert torch.allclose(turned.local_rot[:, 0], Y @ motion.local_rot[:, 0], atol=1e-6)
    with open(tmp_path / "s3.pkl", "wb") as f:
        pickle.dump({"ori": np.zeros((3, 6, 3)), "acc": np.zeros((3, 6, 3)), "gt": random_aa(3)}, f)
    with pytest.raises(InputError, match=r"s3\.pkl: key 'ori' has shape \(3, 6, 3\)"):
        load_totalcapture(tmp_path / "s3.pkl")


def test_dispatcher_walks_directories(tmp_path, model_path):
    (tmp_path / "amass" / "CMU" / "01").mkdir(parents=True)
    write_amass(tmp_path / "amass" / "CMU" / "01" / "01_01_poses.npz", n=9, fps=120)
    write_amass(tmp_path / "amass" / "CMU" / "01" / "01_02_poses.npz", n=9, fps=60)
    np.savez(tmp_path / "amass" / "CMU" / "01" / "shape.npz", betas=np.zeros(16))
    got = list(load_motion_files(tmp_path / "amass", "amass", smpl_model=model_path))
    assert [(p.name, len(m)) for p, m in got] == [("01_01_poses.npz", 5), ("01_02_poses.npz", 9)]
    assert all(m.meta["shape_applied"] for _, m in got)
    write_3dpw(tmp_path / "outdoors.pkl", n=4)
    assert len(list(load_motion_files(tmp_path / "outdoors.pkl", "3dpw"))) == 2
    (tmp_path / "tc").mkdir()
    write_totalcapture(tmp_path / "tc" / "s1_walking2.pkl")
    ((_, tc),) = load_motion_files(tmp_path / "tc", "totalcapture")
    assert tc.meta["real_imu"].ori.shape == (12, 6, 3, 3)
    with pytest.raises(ValueError, match="unknown motion format"):
        next(load_motion_files(tmp_path, "fbx"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no .pkl files"):
        next(load_motion_files(tmp_path / "empty", "aistpp"))
    with pytest.raises(InputError, match="no such file"):
        next(load_motion_files(tmp_path / "nowhere", "amass"))


def test_dispatcher_bvh_hook(tmp_path):
    from bvh_factory import make_bvh
    from diffcap.io.bvh import write_bvh

    write_bvh(make_bvh(frames=20), tmp_path / "clip.bvh")
    ((path, motion),) = load_motion_files(tmp_path, "bvh")
    assert path.name == "clip.bvh" and motion.fps == 60.0
