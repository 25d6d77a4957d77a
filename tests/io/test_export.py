import numpy as np
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.geometry import axis_angle_to_matrix, euler_to_matrix
from diffcap.io.bvh import read_bvh
from diffcap.io.bvh_motion import load_bvh
from diffcap.io.export import export_amass_npz, export_bvh, matrix_to_euler_zxy


def test_euler_zxy_inverts_bvh_convention():
    R = axis_angle_to_matrix(torch.randn(200, 3, dtype=torch.float64))
    assert torch.allclose(euler_to_matrix(matrix_to_euler_zxy(R), "ZXY"), R, atol=1e-9)


def test_bvh_export_reads_back_to_the_same_joints(tmp_path):
    seq = procedural_walk(seconds=2, seed=4)
    export_bvh(tmp_path / "cap.bvh", seq.local_rot, seq.trans, seq.skeleton.offsets, seq.fps)
    bvh = read_bvh(tmp_path / "cap.bvh")
    assert bvh.names[0] == "pelvis" and bvh.joints[0].channels[:3] == ["Xposition", "Yposition", "Zposition"]
    back = load_bvh(tmp_path / "cap.bvh")
    assert back.meta["joint_map"] == "smpl" and back.meta["unit_scale"] == 0.01
    assert (back.joints() - seq.joints()).norm(dim=-1).max() < 1e-3  # metres


def test_amass_npz_export(tmp_path):
    seq = procedural_walk(seconds=1, seed=0)
    export_amass_npz(tmp_path / "a.npz", seq.local_rot, seq.trans, seq.fps)
    z = np.load(tmp_path / "a.npz")
    assert z["poses"].shape == (len(seq), 72) and z["trans"].shape == (len(seq), 3)
    R = axis_angle_to_matrix(torch.from_numpy(z["poses"]).reshape(-1, 24, 3).float())
    assert torch.allclose(R, seq.local_rot, atol=1e-4)
