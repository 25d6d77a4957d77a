"""tools/similar_motion.py (error per motion class and source), tools/compare_evals.py (the gate),
tools/body_check.py's per-bone report."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from tests.tool_module import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("similar_motion")


def _eval(path: Path, clips: list[tuple[str, float, int]]) -> str:
    seqs = [{"name": n, "mpjpe_mm": e, "frames": f, "joint_mpjpe_mm": {"left_knee": e, "head": e / 2}}
            for n, e, f in clips]
    path.write_text(json.dumps({"per_sequence": seqs}))
    return str(path)


def test_frame_weighted_class_errors_and_their_ratio_to_the_reference(tmp_path, tool, capsys):
    ref = _eval(tmp_path / "a.json", [("dataset-1_walk_x", 30.0, 100), ("dataset-1_walk-back_y", 60.0, 50),
                                      ("dataset-1_bow_z", 90.0, 100)])
    other = _eval(tmp_path / "b.json", [("Female1_B14_WalkTurnRight135", 44.0, 10),
                                        ("Female1_D6_CartWheel", 1.0, 9)])
    assert tool.main([f"ref={ref}", f"new={other}", "--joints"]) == 0
    out = capsys.readouterr().out
    assert "| walk | 40.0 (2 clips) | 44.0 (1 clips, +10%) |" in out  # (30*100 + 60*50) / 150
    assert "| run | - | - |" in out
    assert "walk, new: left_knee 44, head 22" in out


def test_a_file_that_is_no_eval_output_is_named(tmp_path, tool, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert tool.main([f"x={bad}"]) == 2
    assert str(bad) in capsys.readouterr().err


def _full(path: Path, errors: dict[str, float]) -> None:
    seqs = [{"name": n, "mpjpe_mm": e, "frames": 10} for n, e in errors.items()]
    mean = sum(errors.values()) / len(errors)
    path.write_text(json.dumps({"per_sequence": seqs, "mpjpe_mm": mean, "pa_mpjpe_mm": mean / 2,
                                "jitter": 0.5, "root_err_m": 0.1}))


def test_the_gate_passes_a_noisy_tie_and_fails_a_consistent_loss(tmp_path, capsys):
    compare = load_tool("compare_evals")
    base, tie, worse = (tmp_path / n for n in ("base", "tie", "worse"))
    for d in (base, tie, worse):
        d.mkdir()
    _full(base / "dev.a.json", {"c1": 20.0, "c2": 30.0, "c3": 40.0, "c4": 50.0})
    _full(tie / "dev.a.json", {"c1": 21.0, "c2": 29.0, "c3": 40.5, "c4": 49.8})  # +0.075 +- 0.43
    _full(worse / "dev.a.json", {"c1": 20.5, "c2": 30.6, "c3": 40.4, "c4": 50.5})  # +0.5 +- 0.04
    assert compare.main([str(base), str(tie)]) == 0
    assert "paired +0.07 +- 0.43 (4 clips)" in capsys.readouterr().out
    assert compare.main([str(base), str(worse)]) == 1
    assert "FAILS" in capsys.readouterr().out
    assert compare.main([str(base), str(tmp_path)]) == 2  # nothing in common


def test_a_set_whose_runs_scored_other_clips_fails_and_bad_arguments_are_named(tmp_path, capsys):
    compare = load_tool("compare_evals")
    base, cand = tmp_path / "base", tmp_path / "cand"
    base.mkdir()
    cand.mkdir()
    _full(base / "dev.a.json", {"c1": 20.0, "c2": 30.0, "c3": 90.0})
    _full(cand / "dev.a.json", {"c1": 20.0, "c2": 30.0})  # c3 failed in the candidate's run
    assert compare.main([str(base), str(cand)]) == 1
    assert "the runs scored different clips" in capsys.readouterr().out
    assert compare.main([str(base), str(cand), "--only", "("]) == 2
    assert "not a regular expression" in capsys.readouterr().err


def test_similar_motion_refuses_a_name_given_twice(tmp_path, tool, capsys):
    a = _eval(tmp_path / "a.json", [("walk_1", 30.0, 100)])
    assert tool.main([f"x={a}", f"x={a}"]) == 2
    assert "given twice" in capsys.readouterr().err


def test_spread_probe_gates_per_frame_on_the_causal_running_median():
    """tools/spread_probe.py: the candidate's error where the past W frames' median spread is
    above tau, the base's elsewhere; a spike shorter than half the window does not switch."""
    probe = load_tool("spread_probe")
    assert probe.causal_median(np.array([1.0, 9.0, 9.0, 1.0]), 2).tolist() == [1.0, 5.0, 9.0, 5.0]
    spread = [1.0] * 4 + [20.0] + [1.0] * 3 + [20.0] * 6  # a one-frame spike, then a run of 6
    clip = {"base": [10.0] * 14, "candidate": [4.0] * 14, "spread": spread}
    base, gated, taken = probe.gated_error({"a": clip}, window=3, tau=8.0)
    # frames 9-13 (the run from its second frame on) take the candidate; the spike does not
    assert base == 10.0 and taken == pytest.approx(5 / 14) and gated == pytest.approx((9 * 10 + 5 * 4) / 14)
    with pytest.raises(ValueError, match="one value per frame"):
        probe.gated_error({"a": {**clip, "spread": spread[:-1]}}, 3, 8.0)


def test_body_checks_per_bone_report_separates_size_from_proportions():
    """Two captures of 23 bones (cm): one with every bone 10 % long (the size wrong, the
    proportions right), one exact but for its neck bone 5 cm long."""
    per_bone = load_tool("body_check").per_bone
    true = np.tile(np.linspace(8.0, 45.0, 23), (2, 1))
    est = true.copy()
    est[0] *= 1.1
    est[1, 11] += 5.0  # bone 12, spine3 -> neck
    rows = per_bone(est, true)
    assert [r["bone"] for r in rows][:3] == ["left_hip", "right_hip", "spine1"] and len(rows) == 23
    neck = rows[11]
    assert neck["bone"] == "neck" and neck["signed_cm"] == pytest.approx((0.1 * true[0, 11] + 5.0) / 2)
    assert neck["within_2cm"] == 0.0  # 10 % of 27 cm and 5 cm: both beyond 2 cm
    # the first capture is exact once its total is put right; the second's neck stays 4.6 cm long
    assert neck["within_2cm_size_exact"] == 0.5
    long = rows[20]  # 41.6 cm: 4.2 cm long in the first capture, exact in the second
    assert long["within_2cm"] == 0.5 and long["within_2cm_size_exact"] == 1.0


def still_bvh(factory, turns: dict[tuple[str, str], float]):
    """The factory's rig standing still, with these (joint, rotation channel) -> degrees set in
    every frame."""
    m = factory.make_bvh(frames=60, max_angle_deg=0.0)
    col = 0
    for joint in m.joints:
        for (name, axis), deg in turns.items():
            if joint.name == name:
                m.channels[:, col + joint.channels.index(axis)] = deg
        col += len(joint.channels)
    return m


def test_frame_conventions_reads_where_a_rig_puts_its_knees(tmp_path, monkeypatch, capsys):
    """A T-pose rig standing still: every child on its T-pose axis and the standing thighs the
    identity; the same rig with its left knee 5 cm in front of the hip and the ankle 5 cm
    behind the knee (a rest whose thigh leans 7.3 degrees, within the frames' snap, so the
    thigh and shin keep the pelvis frame): the knee offset reads 7.3 degrees forward in the
    thigh's frame, the ankle 7.0 back in the shin's, and the rest, standing still, is still
    the identity."""
    import tests.bvh_factory as factory

    from diffcap.io.bvh import write_bvh

    tool = load_tool("frame_conventions")
    plain, leaning = tmp_path / "plain", tmp_path / "leaning"
    plain.mkdir()
    leaning.mkdir()
    write_bvh(factory.make_bvh(frames=60, max_angle_deg=0.0), plain / "still.bvh")
    tree = [(n, p, (0, -39, 5) if n == "LowerLeg_L" else (0, -41, -5) if n == "Foot_L" else o)
            for n, p, o in factory.BANDAI_TREE]  # Bandai's names: LowerLeg is the knee, Foot the ankle
    monkeypatch.setattr(factory, "BANDAI_TREE", tree)
    write_bvh(factory.make_bvh(frames=60, max_angle_deg=0.0), leaning / "still.bvh")
    a, b = tool.rig_report(str(plain), 5), tool.rig_report(str(leaning), 5)
    assert all(abs(x) < 0.01 for pair in a["offsets_deg"].values() for x in pair)
    assert a["standing_clips"] == 1 and max(abs(x) for x in a["left_thigh_standing_deg"]) < 0.01
    knee = math.degrees(math.atan2(5, 39))
    assert b["offsets_deg"]["left_knee"][0] == pytest.approx(knee, abs=0.05)
    assert b["offsets_deg"]["left_ankle"][0] == pytest.approx(-math.degrees(math.atan2(5, 41)), abs=0.05)
    assert b["offsets_deg"]["right_knee"] == pytest.approx((0.0, 0.0), abs=0.01)
    assert b["standing_clips"] == 1 and max(abs(x) for x in b["left_thigh_standing_deg"]) < 0.01
    # the plain rig standing with its left hip turned 5 degrees about X (the hip axis) in every
    # frame: the standing thigh reads that rotation, the right one the identity
    monkeypatch.undo()  # the plain tree again
    flexed = tmp_path / "flexed"
    flexed.mkdir()
    write_bvh(still_bvh(factory, {("UpperLeg_L", "Xrotation"): 5.0}), flexed / "still.bvh")
    c = tool.rig_report(str(flexed), 5)
    assert c["standing_clips"] == 1
    assert c["left_thigh_standing_deg"] == pytest.approx([5.0, 0.0, 0.0], abs=0.01)
    assert c["right_thigh_standing_deg"] == pytest.approx([0.0, 0.0, 0.0], abs=0.01)
    assert tool.main([f"plain={plain}", f"leaning={leaning}"]) == 0
    out = capsys.readouterr().out
    assert "plain: 1 clips" in out and "left_knee +7.3/" in out


def test_rebase_probe_turns_frames_and_keeps_the_joints(tmp_path, monkeypatch):
    """Re-basing a frame moves no joint; the direction rule puts a leaning rig's knee and ankle
    on a straight rig's directions; the standing rule makes a rig that stands with its left hip
    flexed 5 degrees read the straight rig's standing thigh (the identity)."""
    import dataclasses

    import tests.bvh_factory as factory
    import torch

    from diffcap.body.skeleton import forward_kinematics
    from diffcap.errors import InputError
    from diffcap.io.bvh import write_bvh
    from diffcap.io.formats import load_sequences

    tool = load_tool("rebase_probe")
    plain, leaning, flexed = tmp_path / "plain.bvh", tmp_path / "leaning.bvh", tmp_path / "flexed.bvh"
    write_bvh(factory.make_bvh(frames=60, max_angle_deg=20.0), plain)
    write_bvh(factory.make_bvh(frames=60, max_angle_deg=0.0), tmp_path / "still.bvh")
    write_bvh(still_bvh(factory, {("UpperLeg_L", "Xrotation"): 5.0}), flexed)
    tree = [(n, p, (0, -39, 5) if n == "LowerLeg_L" else (0, -41, -5) if n == "Foot_L" else o)
            for n, p, o in factory.BANDAI_TREE]
    monkeypatch.setattr(factory, "BANDAI_TREE", tree)
    write_bvh(factory.make_bvh(frames=60, max_angle_deg=20.0), leaning)
    monkeypatch.undo()
    files = (plain, leaning, flexed, tmp_path / "still.bvh")
    seq = {p.stem: next(iter(load_sequences(p, "bvh")))[1] for p in files}

    from diffcap.geometry import rotation_between

    turn = rotation_between(torch.tensor([0.0, 1, 0], dtype=torch.float64),
                            torch.tensor([0.0, 0, 1], dtype=torch.float64))
    assert torch.allclose(turn @ torch.tensor([0.0, 1, 0], dtype=torch.float64),
                          torch.tensor([0.0, 0, 1], dtype=torch.float64), atol=1e-12)
    assert tool.angle_deg(turn) == pytest.approx(90.0, abs=1e-6)
    s = seq["leaning"]
    moved = tool.rebase_frame(s, 4, turn)  # any turn: the joints stay
    before = forward_kinematics(s.local_rot.double(), s.skeleton.offsets.double())[1]
    after = forward_kinematics(moved.local_rot.double(), moved.skeleton.offsets.double())[1]
    assert (before - after).abs().max() < 1e-6
    assert not torch.allclose(moved.local_rot[:, 4], s.local_rot[:, 4])

    rots = tool.direction_rotations([s], [seq["plain"]], [1, 4])
    assert tool.angle_deg(rots[1]) == pytest.approx(math.degrees(math.atan2(5, 39)), abs=0.05)
    straight = tool.apply(s, rots)
    for c in (4, 7):
        d = straight.skeleton.offsets[c].double()
        assert torch.allclose(d / d.norm(), seq["plain"].skeleton.offsets[c].double()
                              / seq["plain"].skeleton.offsets[c].double().norm(), atol=1e-5)

    std = tool.standing_rotations([seq["flexed"]], [seq["still"]], [1])
    assert tool.angle_deg(std[1]) == pytest.approx(5.0, abs=0.01)
    calibrated = tool.apply(seq["flexed"], std)
    assert tool.angle_deg(tool.standing_median([calibrated], 1)) == pytest.approx(0.0, abs=0.01)
    # parents and children together: the pelvis tilted, the left hip and knee turned, still
    tilt = still_bvh(factory, {("Hips", "Xrotation"): 3.0, ("UpperLeg_L", "Zrotation"): 4.0,
                               ("LowerLeg_L", "Xrotation"): -3.0})
    write_bvh(tilt, tmp_path / "tilt.bvh")
    t = next(iter(load_sequences(tmp_path / "tilt.bvh", "bvh")))[1]
    rots = tool.standing_rotations([t], [seq["still"]], [0, 1, 4])
    assert tool.angle_deg(rots[0]) == pytest.approx(3.0, abs=0.05)
    done = tool.apply(t, rots)
    want_up = tool.standing_median([seq["still"]], 0)
    assert torch.allclose(tool.standing_median([done], 0), want_up, atol=1e-6)
    for j in (1, 4):
        want = tool.standing_median([seq["still"]], j)
        assert torch.allclose(tool.standing_median([done], j), want, atol=1e-6)
    p0 = forward_kinematics(t.local_rot.double(), t.skeleton.offsets.double())[1]
    p1 = forward_kinematics(done.local_rot.double(), done.skeleton.offsets.double())[1]
    assert (p0 - p1).abs().max() < 1e-6
    f = seq["flexed"]
    short = dataclasses.replace(f, local_rot=f.local_rot[:5], trans=f.trans[:5])
    with pytest.raises(InputError, match="stands"):  # 5 frames: too short to calibrate on
        tool.standing_rotations([short], [seq["still"]], [1])


def test_jdm_windows_reads_the_camera_only_through_the_token(tmp_path, capsys):
    """The no-camera figure drops the keypoint token: moving every keypoint changes the
    camera figure and leaves it; a set that matches no shard is one clear error."""
    import dataclasses

    import torch
    from tests.train.test_train import write_walk_shards

    from diffcap.models.checkpoint import load_checkpoint
    from diffcap.models.shipped import SHIPPED as SHIPPED_MODEL
    from diffcap.train.dataset import ShardDataset

    tool = load_tool("jdm_windows")
    write_walk_shards(tmp_path / "shards", range(2), seconds=2.0)
    model = load_checkpoint(SHIPPED_MODEL).eval()
    batch = ShardDataset(tmp_path / "shards").sample(4, torch.Generator().manual_seed(0))
    x_T = torch.randn((4, batch.imu.shape[1], 69), generator=torch.Generator().manual_seed(1))
    moved = dataclasses.replace(batch, kp=batch.kp + torch.tensor([40.0, -25.0, 0.0]))
    cam, nocam = (tool.jdm_mpjpe_mm(model, batch, x_T, c) for c in (True, False))
    assert 0 < cam < 1000 and 0 < nocam < 1000
    assert tool.jdm_mpjpe_mm(model, moved, x_T, False) == pytest.approx(nocam, abs=1e-6)
    assert tool.jdm_mpjpe_mm(model, moved, x_T, True) != pytest.approx(cam, abs=1e-3)
    # a known case of the direction error: the left ankle turned 10 degrees about the knee
    from diffcap.geometry import axis_rotation

    truth = batch.joints_root
    turned = truth.clone()
    knee, ankle = truth[..., 3, :], truth[..., 6, :]  # joints 4 and 7 (the pelvis is not in the 23)
    turned[..., 6, :] = knee + (ankle - knee) @ axis_rotation("X", torch.tensor(0.1745329)).T
    err = tool.bone_direction_deg(turned, truth)
    assert float(err["shin"].min()) == pytest.approx(10.0, abs=0.01)
    assert float(err["shin"].max()) == pytest.approx(10.0, abs=0.01)
    assert all(float(err[b].max()) < 1e-3 for b in ("thigh", "upper arm", "forearm", "spine"))
    args = ["--shards", str(tmp_path / "shards"), "--windows", "8", "--threads", "1"]
    assert tool.main([*args, "--directions", "--set", "walks=walk", f"shipped={SHIPPED_MODEL}"]) == 0
    out = capsys.readouterr().out
    assert "walks" in out and "bone directions" in out and "shin" in out
    assert tool.main([*args, "--set", "none=nomatch", f"shipped={SHIPPED_MODEL}"]) == 2
    assert "no shards" in capsys.readouterr().err


def test_body_checks_follow_slope_reads_how_much_of_a_generated_change_the_estimate_takes():
    """Rows of a rig and two generated skeletons whose thighs are 10 % / 5 % longer: an estimate
    that takes half of each change (in log) follows 0.5; one that ignores it, 0."""
    tool = load_tool("body_check")
    true = np.linspace(8.0, 45.0, 23)

    def row(name, thigh, est_thigh):
        t, e = true.copy(), true.copy() * 1.02
        t[[3, 4]] *= thigh  # bones 4, 5 (the knees): the thighs
        e[[3, 4]] *= est_thigh
        return {"name": name, "scale": 1.0, "true_cm": t.tolist(), "est_cm": e.tolist()}

    half = tool.follow_slopes([row("c", 1.0, 1.0), row("c#shape1", 1.10, 1.10**0.5),
                               row("c#shape2", 1.05, 1.05**0.5)])
    assert half["thighs"] == pytest.approx(0.5, abs=1e-9)
    assert math.isnan(half["shins"])  # no change drawn there: nothing to follow
    none = tool.follow_slopes([row("c", 1.0, 1.0), row("c#shape1", 1.10, 1.0)])
    assert none["thighs"] == pytest.approx(0.0, abs=1e-9)
