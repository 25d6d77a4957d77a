"""The command line (DESIGN interfaces 2 and 3): outputs, exit codes and one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from bvh_factory import make_bvh
from diffcap.cli import main
from diffcap.data.procedural import procedural_walk
from diffcap.data.recording import Recording
from diffcap.data.synthesize import synthesize_recording
from diffcap.io.bvh import BvhJoint, BvhMotion, write_bvh
from diffcap.models.checkpoint import save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel

SUBCOMMANDS = ("synth", "preprocess", "train", "eval", "capture", "demo")


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(TwoStageModel(ModelConfig.from_preset("tiny")),
                           tmp_path_factory.mktemp("ckpt") / "tiny")


@pytest.fixture(scope="module")
def wrong_version_ckpt(tiny_ckpt, tmp_path_factory) -> Path:
    import shutil

    dest = tmp_path_factory.mktemp("ckpt_v2") / "v2"
    shutil.copytree(tiny_ckpt, dest)
    cfg = json.loads((dest / "config.json").read_text())
    cfg["version"] = 2
    (dest / "config.json").write_text(json.dumps(cfg))
    return dest


def _recording(tmp_path: Path, frames: int, name: str = "take") -> Path:
    rec = synthesize_recording(procedural_walk(frames / 60.0, seed=1), "clean", seed=2)
    assert rec.num_frames == frames
    return rec.save(tmp_path / f"{name}.npz")


def _one_line_error(err: str, *words: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])


@pytest.mark.parametrize("cmd", SUBCOMMANDS)
def test_every_subcommand_has_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: diffcap " + cmd) and "(default:" in out


def test_synth_writes_a_loadable_recording_with_ground_truth(tmp_path, capsys):
    src = tmp_path / "src" / "dance_01.bvh"
    src.parent.mkdir()
    write_bvh(make_bvh(frames=60, seed=4), src)
    out = tmp_path / "out"
    rc = main(["synth", "--data", str(src), "--format", "bvh", "--condition", "occluded",
               "--seed", "7", "--out", str(out)])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["dance_01.npz"]
    rec = Recording.load(out / "dance_01.npz")
    assert rec.has_ground_truth and rec.gt_joints is not None and rec.rest_offsets is not None
    assert rec.meta["condition"] == "occluded" and rec.meta["seed"] == 7
    assert rec.num_frames == 119 or rec.num_frames == 120  # 60 frames at 30 fps -> 60 fps
    assert rec.fps == 60.0
    assert "dance_01.npz" in capsys.readouterr().out


def test_synth_seed_changes_the_camera(tmp_path):
    src = tmp_path / "a.bvh"
    write_bvh(make_bvh(frames=30, seed=0), src)
    for seed in (0, 1):
        assert main(["synth", "--data", str(src), "--format", "bvh", "--seed", str(seed),
                     "--out", str(tmp_path / str(seed))]) == 0
    a, b = Recording.load(tmp_path / "0" / "a.npz"), Recording.load(tmp_path / "1" / "a.npz")
    np.testing.assert_allclose(a.gt_joints, b.gt_joints)
    assert not np.allclose(a.cam_t, b.cam_t)


def _unknown_skeleton() -> BvhMotion:
    joints = [BvhJoint("Pelvis", -1, np.zeros(3), ["Xposition", "Yposition", "Zposition",
                                                   "Zrotation", "Xrotation", "Yrotation"]),
              BvhJoint("Thing", 0, np.array([0.0, 10.0, 0.0]), ["Zrotation", "Xrotation", "Yrotation"])]
    return BvhMotion(joints, 1 / 30, np.zeros((5, 9)))


@pytest.mark.parametrize("kind", ["no_motion", "truncated", "unknown_skeleton", "binary"])
def test_synth_on_a_malformed_bvh_fails_cleanly(tmp_path, capsys, kind):
    bad = tmp_path / f"bad_{kind}.bvh"
    if kind == "no_motion":
        bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n")
    elif kind == "truncated":
        write_bvh(make_bvh(frames=20), bad)
        bad.write_text(bad.read_text()[:-200])
    elif kind == "unknown_skeleton":
        write_bvh(_unknown_skeleton(), bad)
    else:
        bad.write_bytes(bytes(range(256)) * 4)
    rc = main(["synth", "--data", str(bad), "--format", "bvh", "--out", str(tmp_path / "out")])
    assert rc != 0
    err = capsys.readouterr().err
    assert str(bad) in err and "Traceback" not in err, err
    assert not list((tmp_path / "out").glob("*.npz"))


def test_synth_folder_with_one_bad_file_writes_the_good_ones(tmp_path, capsys):
    write_bvh(make_bvh(frames=30, seed=1), tmp_path / "good.bvh")
    (tmp_path / "bad.bvh").write_text("garbage")
    assert main(["synth", "--data", str(tmp_path), "--format", "bvh", "--out", str(tmp_path / "o")]) == 0
    assert [p.name for p in (tmp_path / "o").glob("*.npz")] == ["good.npz"]
    cap = capsys.readouterr()
    assert "bad.bvh" in cap.err and "1 file(s) skipped" in cap.out


def test_synth_unknown_condition_is_a_clean_error(tmp_path, capsys):
    write_bvh(make_bvh(frames=30), tmp_path / "a.bvh")
    with pytest.raises(SystemExit) as e:  # a usage error, found before any file is read
        main(["synth", "--data", str(tmp_path / "a.bvh"), "--format", "bvh", "--condition", "foggy",
              "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--condition" in err and "foggy" in err and "occluded" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()
    assert main(["synth", "--data", str(tmp_path / "a.bvh"), "--format", "bvh", "--condition", "noisy:0.02",
                 "--out", str(tmp_path / "o")]) == 0


def _run_with_checkpoint(cmd: str, ckpt: Path, tmp_path: Path) -> int:
    rec = _recording(tmp_path, 40)
    if cmd == "eval":
        return main(["eval", "--checkpoint", str(ckpt), "--inputs", str(rec), "--json",
                     str(tmp_path / "m.json")])
    return main(["capture", "--checkpoint", str(ckpt), "--inputs", str(rec), "--out",
                 str(tmp_path / "c.npz")])


@pytest.mark.parametrize("cmd", ["eval", "capture"])
def test_missing_checkpoint_is_exit_2_naming_the_path(cmd, tmp_path, capsys):
    missing = tmp_path / "no_such_ckpt"
    assert _run_with_checkpoint(cmd, missing, tmp_path) == 2
    _one_line_error(capsys.readouterr().err, f"diffcap {cmd}: error", str(missing))
    assert not (tmp_path / "m.json").exists() and not (tmp_path / "c.npz").exists()


@pytest.mark.parametrize("cmd", ["eval", "capture"])
def test_wrong_version_checkpoint_is_exit_2_naming_the_path(cmd, wrong_version_ckpt, tmp_path, capsys):
    assert _run_with_checkpoint(cmd, wrong_version_ckpt, tmp_path) == 2
    _one_line_error(capsys.readouterr().err, str(wrong_version_ckpt), "version 2")
    assert not (tmp_path / "m.json").exists() and not (tmp_path / "c.npz").exists()


def test_capture_of_a_bad_recording_is_exit_2(tiny_ckpt, tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"")
    rc = main(["capture", "--checkpoint", str(tiny_ckpt), "--inputs", str(bad), "--out",
               str(tmp_path / "c.npz")])
    assert rc == 2
    _one_line_error(capsys.readouterr().err, str(bad))


@pytest.mark.parametrize("frames", [100, 40])
def test_capture_writes_the_capture_format(tiny_ckpt, tmp_path, frames):
    torch.set_num_threads(1)
    rec = _recording(tmp_path, frames)
    out = tmp_path / "deep" / "cap.npz"
    assert main(["capture", "--checkpoint", str(tiny_ckpt), "--inputs", str(rec), "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert str(z["format"]) == "diffcap-capture" and int(z["version"]) == 1
        assert float(z["fps"]) == 60.0
        local_rot, trans, joints, ts = z["local_rot"], z["trans"], z["joints"], z["timestamp"]
        meta = json.loads(str(z["meta"]))
    assert local_rot.shape == (frames, 24, 3, 3)
    assert trans.shape == (frames, 3) and joints.shape == (frames, 24, 3) and ts.shape == (frames,)
    for a in (local_rot, trans, joints, ts):
        assert np.isfinite(a).all()
    eye = np.broadcast_to(np.eye(3), local_rot.shape)
    np.testing.assert_allclose(local_rot @ np.swapaxes(local_rot, -1, -2), eye, atol=1e-4)
    np.testing.assert_allclose(np.linalg.det(local_rot), 1.0, atol=1e-4)
    np.testing.assert_allclose(ts, np.arange(frames) / 60.0, atol=1e-9)
    np.testing.assert_allclose(joints[:, 0], trans, atol=1e-5)  # joint 0 is the pelvis
    assert meta["method"] == "diffcap" and meta["model"] == str(tiny_ckpt)


def test_capture_accepts_a_training_run_folder(tiny_ckpt, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_ckpt, run / "checkpoint")
    rec = _recording(tmp_path, 40)
    assert main(["capture", "--checkpoint", str(run), "--inputs", str(rec), "--method",
                 "diffcap-no-camera", "--out", str(tmp_path / "c.npz")]) == 0
    with np.load(tmp_path / "c.npz") as z:
        assert json.loads(str(z["meta"]))["method"] == "diffcap-no-camera"


def test_eval_writes_the_metrics_json(tiny_ckpt, tmp_path):
    torch.set_num_threads(1)
    inputs = tmp_path / "recs"
    inputs.mkdir()
    _recording(inputs, 70, "a")
    _recording(inputs, 40, "b")
    out = tmp_path / "res" / "m.json"
    assert main(["eval", "--checkpoint", str(tiny_ckpt), "--inputs", str(inputs), "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for k in ("method", "sequences", "frames", "mpjpe_mm", "pa_mpjpe_mm", "jdm_mpjpe_mm", "jitter",
              "root_err_m", "per_sequence"):
        assert k in res, k
    assert res["method"] == "diffcap" and res["sequences"] == 2 and res["frames"] == 110
    assert [s["name"] for s in res["per_sequence"]] == ["a", "b"]
    assert res["mpjpe_mm"] > 0 and res["pa_mpjpe_mm"] <= res["mpjpe_mm"]


def test_cli_method_names_match_the_inference_registry():
    from diffcap.cli import METHOD_NAMES
    from diffcap.inference import methods

    assert METHOD_NAMES == tuple(methods.METHOD_NAMES)


def test_train_rejects_an_unknown_condition_before_loading_anything(tmp_path, capsys):
    rc = main(["train", "--shards", str(tmp_path / "missing"), "--out", str(tmp_path / "run"),
               "--conditions", "clean,foggy"])
    assert rc != 0
    err = capsys.readouterr().err
    assert "--conditions" in err and "foggy" in err and "Traceback" not in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("cmd", ["eval", "train"])
def test_a_negative_guidance_scale_is_a_usage_error(tmp_path, capsys, cmd):
    args = (["eval", "--data", str(tmp_path), "--format", "bvh", "--json", str(tmp_path / "r.json")]
            if cmd == "eval" else ["train", "--shards", str(tmp_path), "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit) as e:
        main([*args, "--guidance", "-1"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--guidance" in err and ">= 0" in err and "Traceback" not in err, err
    assert not (tmp_path / "r.json").exists() and not (tmp_path / "run").exists()


@pytest.mark.parametrize("extra", [["--conditions", ","], ["--method", "imu-only", "--conditions", "clean"],
                                   ["--method", "imu-only", "--guidance", "3"]])
def test_train_flags_that_cannot_apply_are_refused(tmp_path, capsys, extra):
    rc = main(["train", "--shards", str(tmp_path / "missing"), "--out", str(tmp_path / "run"), *extra])
    assert rc != 0
    err = capsys.readouterr().err
    assert extra[-2] in err and "Traceback" not in err, err
    assert not (tmp_path / "run").exists()


def test_eval_applies_the_saved_refinement_unless_no_refine(tmp_path):
    from dataclasses import replace

    from diffcap.inference.refine import RefineConfig

    torch.manual_seed(0)
    m = TwoStageModel(ModelConfig.from_preset("tiny"))
    m.config = replace(m.config, refine=RefineConfig(iters=5))
    ckpt = save_checkpoint(m, tmp_path / "refined")
    inputs = tmp_path / "recs"
    inputs.mkdir()
    _recording(inputs, 70, "a")
    res = {}
    for flag in ([], ["--no-refine"]):
        out = tmp_path / f"m{len(flag)}.json"
        args = ["eval", "--checkpoint", str(ckpt), "--inputs", str(inputs), "--json", str(out), *flag]
        assert main(args) == 0
        res[bool(flag)] = json.loads(out.read_text())
    assert res[False]["refine"] == RefineConfig(iters=5).to_dict() and res[True]["refine"] is None
    assert res[False]["mpjpe_mm"] != res[True]["mpjpe_mm"]
    out = tmp_path / "nc.json"
    assert main(["eval", "--checkpoint", str(ckpt), "--inputs", str(inputs), "--json", str(out),
                 "--method", "diffcap-no-camera"]) == 0
    assert json.loads(out.read_text())["refine"] is None
