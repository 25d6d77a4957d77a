import numpy as np
import pytest
import torch

from bvh_factory import make_bvh
from diffcap.body import forward_kinematics
from diffcap.body.retarget import retarget
from diffcap.errors import InputError
from diffcap.io.bvh import format_bvh, parse_bvh, read_bvh, write_bvh
from diffcap.io.bvh_motion import load_bvh


def test_write_read_identity(tmp_path):
    m = make_bvh(order="YXZ")
    write_bvh(m, tmp_path / "a.bvh")
    back = read_bvh(tmp_path / "a.bvh")
    assert back.names == m.names
    assert np.allclose(back.channels, m.channels, atol=1e-6)
    assert [j.channels for j in back.joints] == [j.channels for j in m.joints]
    r0, p0 = m.global_transforms()
    r1, p1 = back.global_transforms()
    assert torch.allclose(p0, p1, atol=1e-5) and torch.allclose(r0, r1, atol=1e-6)


def test_position_channels_replace_offset():
    m = make_bvh(frames=3)
    ji = m.index("LowerArm_L")
    col = sum(len(j.channels) for j in m.joints[:ji])
    m.channels[:, col] += 10.0  # move the elbow 10 units along its parent's x
    _, pos = m.global_transforms()
    _, pos0 = make_bvh(frames=3).global_transforms()
    d = (pos[:, ji] - pos0[:, ji]).norm(dim=-1)
    assert torch.allclose(d, torch.full_like(d, 10.0), atol=1e-6)


@pytest.mark.parametrize(
    "kw", [dict(), dict(order="XYZ", six_channels_everywhere=False),
           dict(z_up=True, unit_scale=0.01), dict(order="YZX", unit_scale=10.0),
           dict(unit_scale=1 / 2.54)],
)
def test_retarget_reproduces_source_positions(kw, tmp_path):
    m = make_bvh(frames=30, **kw)
    write_bvh(m, tmp_path / "m.bvh")
    seq = load_bvh(tmp_path / "m.bvh", fps=1 / m.frame_time)  # no resampling
    glob_r, glob_p = m.global_transforms()
    names = m.names
    # Compare every anchored joint with the source joint it stands on, in metres, Y up.
    scale = {1.0: 0.01, 0.01: 1.0, 10.0: 0.001, 1 / 2.54: 0.0254}[kw.get("unit_scale", 1.0)]
    conv = torch.eye(3, dtype=torch.float64)
    if kw.get("z_up"):
        conv = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64)
    src = scale * glob_p @ conv.T
    joints = seq.joints().double()
    pairs = {"pelvis": "Hips", "left_knee": "LowerLeg_L", "right_ankle": "Foot_R", "head": "Head",
             "left_wrist": "Hand_L", "right_elbow": "LowerArm_R", "left_foot": "Toes_L", "neck": "Neck"}
    from diffcap.indices import JOINT_INDEX
    for smpl, s in pairs.items():
        err = (joints[:, JOINT_INDEX[smpl]] - src[:, names.index(s)]).norm(dim=-1).max()
        assert err < 1e-3, (smpl, float(err))
    assert not seq.joint_valid[22] and not seq.joint_valid[23] and seq.joint_valid[:22].all()


def test_retarget_fk_exact_on_all_joints():
    m = make_bvh(frames=20, seed=3)
    glob_r, glob_p = m.global_transforms()
    rt = retarget(m.names, glob_r, glob_p, scale=0.01)
    _, joints = forward_kinematics(rt.local_rot, rt.skeleton.offsets.double(), rt.trans)
    assert (joints - rt.source_joints).norm(dim=-1).max() < 1e-3


def test_retarget_of_t_pose_gives_smpl_like_frames():
    m = make_bvh(frames=2, six_channels_everywhere=False)
    m.channels[:, 3:] = 0.0  # keep the root position, zero every rotation: the rig's T-pose
    glob_r, glob_p = m.global_transforms()
    rt = retarget(m.names, glob_r, glob_p, scale=0.01)
    from diffcap.indices import JOINT_INDEX as J
    off = rt.skeleton.offsets
    assert off[J["left_elbow"], 0] > 0.2 and off[J["right_elbow"], 0] < -0.2
    assert off[J["left_knee"], 1] < -0.3 and off[J["spine2"], 1] > 0.05
    # The rig faces +Z with its left along +X, as SMPL does: the root turns by (almost) nothing.
    angle = torch.acos(((rt.local_rot[0, 0].trace() - 1) / 2).clamp(-1, 1))
    assert angle < 0.35


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda t: t[: t.index("MOTION")], "no MOTION"),
        (lambda t: t[: len(t) - 200], "truncated"),
        (lambda t: t.replace("OFFSET", "OFFSTE", 1), "unexpected token"),
        (lambda t: t.replace("Zrotation", "Wrotation", 1), "unknown channel"),
        (lambda t: t.replace("Frames:", "Framez:"), "Frames:"),
    ],
)
def test_malformed_bvh_names_file_and_problem(tmp_path, mutate, message):
    text = format_bvh(make_bvh(frames=5))
    p = tmp_path / "bad.bvh"
    p.write_text(mutate(text))
    with pytest.raises(InputError) as e:
        read_bvh(p)
    assert "bad.bvh" in str(e.value) and message in str(e.value)


def test_nan_in_motion_is_refused():
    text = format_bvh(make_bvh(frames=5))
    lines = text.splitlines()
    lines[-1] = "nan " + lines[-1].split(" ", 1)[1]
    with pytest.raises(InputError, match="NaN"):
        parse_bvh("\n".join(lines), "x.bvh")


def test_resampled_to_60fps(tmp_path):
    m = make_bvh(frames=31)  # 1 s at 30 fps
    write_bvh(m, tmp_path / "m.bvh")
    seq = load_bvh(tmp_path / "m.bvh")
    assert seq.fps == 60.0 and len(seq) == 61


def test_rest_twist_reference_is_the_same_for_every_clip(tmp_path):
    from diffcap.geometry import matrix_to_6d

    rows = []
    for seed in (1, 2):
        m = make_bvh(frames=30, seed=seed)
        write_bvh(m, tmp_path / f"m{seed}.bvh")
        seq = load_bvh(tmp_path / f"m{seed}.bvh", fps=30, twist_reference="rest")
        glob_r, _ = m.global_transforms()
        # The per-joint correction T = R_smpl^T R_src is constant; compare it across clips.
        from diffcap.body import local_to_global

        R = local_to_global(seq.local_rot.double())
        src = glob_r[:, m.index("LowerArm_L")]
        rows.append(matrix_to_6d(R[0, 18].T @ src[0]))
    assert torch.allclose(rows[0], rows[1], atol=1e-5)
