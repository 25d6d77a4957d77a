"""The same world motion written on differently built skeletons gives the same IMU signals and
the same capture (twist_reference="rest"); the rigs are :mod:`rig_factory`'s."""

from __future__ import annotations

import pytest
import torch

from diffcap.body import EVAL_JOINTS
from diffcap.body.motion import MotionSequence
from diffcap.body.retarget import UP_TO_Y
from diffcap.data.synthesize import synthesize_recording
from diffcap.geometry import geodesic_angle
from diffcap.io.bvh import read_bvh
from diffcap.io.bvh_motion import load_bvh
from diffcap.sensors.camera import place_camera_looking_at
from diffcap.sensors.imu import synthesize_imu
from rig_factory import all_rigs, bandai_rig, source_motion, write_rig


def _imu(seq: MotionSequence) -> torch.Tensor:
    glob, joints = seq.fk()
    return synthesize_imu(glob.double(), joints.double(), seq.fps)[0]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    motion = source_motion()
    tmp = tmp_path_factory.mktemp("rigs")
    rigs = all_rigs(tmp, motion)
    seqs = {name: load_bvh(path, twist_reference="rest") for name, (path, _, _) in rigs.items()}
    return motion, rigs, seqs


def test_each_file_holds_the_source_motion(written):
    motion, rigs, _ = written
    for name, (path, pos, rig) in rigs.items():
        if pos is None:
            continue
        m = read_bvh(path)
        _, p = m.global_transforms()
        file_pos = (p / rig.unit) @ UP_TO_Y[rig.up].T  # metres, Y up
        named = [m.index(k.name) for k in rig.joints]
        assert (file_pos[:, named] - pos).norm(dim=-1).max() < 1e-5, name


def test_every_rig_gives_the_source_imu_orientations(written):
    motion, rigs, seqs = written
    ref = _imu(motion)
    worst = {}
    for name, seq in seqs.items():
        assert len(seq) == len(motion) and seq.fps == 60.0, name
        err = torch.rad2deg(geodesic_angle(_imu(seq), ref))
        worst[name] = float(err.max())
    assert max(worst.values()) < 1.0, worst
    frames_from = {n: s.meta["bone_frames_from"] for n, s in seqs.items()}
    assert frames_from["bandai_along_x"].startswith("frame ")  # its rest is no body pose
    assert all(v.startswith("rest") for n, v in frames_from.items() if n != "bandai_along_x"), frames_from
    assert all("+ hinges" in v for v in frames_from.values()), frames_from


def test_collars_mean_the_same_whatever_posture_the_rest_gives_them(written):
    """A T-pose rest raises the collars, a relaxed one lowers them 25 degrees: the body frame
    alone would make the same collar posture a different rotation on each (the retargeted
    collars differed by the rest's 25 degrees, and a T-pose rest's by 30 from the rig tables'
    arms-down references on real rigs). Re-based on the clip's arms-down frames, every rig's
    collars turn alike, and with the arms down they are the identity."""
    from diffcap.body.bone_frames import COLLAR_ARMS

    _, _, seqs = written
    assert all(s.meta["bone_frames_from"].endswith("+ arms-down collars") for s in seqs.values())
    ref = seqs["bandai"].local_rot.double()
    walk = slice(60, None)  # the walk after the T-pose second: arms down
    for name, seq in seqs.items():
        for collar, _, _ in COLLAR_ARMS:
            err = torch.rad2deg(geodesic_angle(seq.local_rot.double()[:, collar], ref[:, collar]))
            assert float(err.max()) < 1.0, (name, collar, float(err.max()))
            rot = seq.local_rot.double()[walk, collar]
            still = torch.rad2deg(geodesic_angle(rot, torch.eye(3, dtype=torch.float64).expand_as(rot)))
            assert float(still.median()) < 3.0, (name, collar, float(still.median()))


def test_every_rig_gives_the_source_joints(written):
    motion, _, seqs = written
    ref = motion.joints().double()[:, list(EVAL_JOINTS)]
    for name, seq in seqs.items():
        err = (seq.joints().double()[:, list(EVAL_JOINTS)] - ref).norm(dim=-1).max()
        assert err < 1e-3, (name, float(err))


def test_sensors_do_not_follow_where_a_rig_puts_its_spine_and_head_joints(tmp_path):
    """Two rigs of one motion, one with its first spine joint 8 cm lower and further back and
    its head joint 5 cm higher: the same sensors. The legacy rule read the pelvis frame from
    pelvis -> spine1 and the head frame from neck -> head, so both tilted with the rig."""
    motion = source_motion(spine1_still=True)
    imus = {}
    for name, spine, head in (("mid", "spine1", "head"),
                              ("moved", ("spine1", (0.0, -0.06, -0.05)), ("head", (0.0, 0.05, -0.01)))):
        path = tmp_path / f"{name}.bvh"
        write_rig(bandai_rig(spine_at=spine, head_at=head), motion, path)
        for twist in ("rest", "frame0"):
            imus[twist, name] = _imu(load_bvh(path, twist_reference=twist))
    new = torch.rad2deg(geodesic_angle(imus["rest", "mid"], imus["rest", "moved"])).amax(0)
    old = torch.rad2deg(geodesic_angle(imus["frame0", "mid"], imus["frame0", "moved"])).amax(0)
    assert new.max() < 0.1, new
    assert old[5] > 10 and old[4] > 10, old  # pelvis and head sensors of the legacy rule


def test_every_rig_gives_the_same_capture(written):
    from diffcap.inference.pipeline import CaptureConfig, Pipeline
    from diffcap.models.config import ModelConfig
    from diffcap.models.two_stage import TwoStageModel

    motion, _, seqs = written
    torch.manual_seed(0)
    model = TwoStageModel(ModelConfig.from_preset("tiny")).eval()
    cam = place_camera_looking_at(motion.joints(), torch.Generator().manual_seed(5), keep_in_view=True)
    pipe = Pipeline(model, CaptureConfig())
    joints = {}
    for name, seq in seqs.items():
        rec = synthesize_recording(seq, "clean", seed=2, camera=cam)
        joints[name] = pipe.capture(rec).joints[:, list(EVAL_JOINTS)].double()
    ref = joints["bandai"]
    mpjpe = {n: float((j - ref).norm(dim=-1).mean()) * 1000 for n, j in joints.items()}
    assert max(mpjpe.values()) < 5.0, mpjpe
