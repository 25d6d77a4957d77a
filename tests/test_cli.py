"""The command line (the stable CLI and capture-output interfaces, README and
docs/recording-format.md): outputs, exit codes and one-line errors; the options made from
dataclasses (:mod:`diffcap.cliargs`)."""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
import torch

from bvh_factory import make_bvh
from diffcap.cli import COMMANDS, build_parser, main
from diffcap.cliargs import Opt, add_options, checked, field_docs, from_args
from diffcap.data.procedural import procedural_walk
from diffcap.data.recording import Recording
from diffcap.data.synthesize import synthesize_recording
from diffcap.io.bvh import BvhJoint, BvhMotion, write_bvh
from diffcap.models.checkpoint import save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel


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


@pytest.mark.parametrize("cmd", list(COMMANDS))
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
    # A file failed: exit 1, and the good one is still written.
    assert main(["synth", "--data", str(tmp_path), "--format", "bvh", "--out", str(tmp_path / "o")]) == 1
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
    doubt = meta["diffusion_doubt"]  # the JDM windows' disagreement, summarised (None: one window)
    if frames > 60:
        assert doubt["median_mm"] > 0 and 0 <= doubt["unsure_pct"] <= 100 and doubt["window_frames"] == 120
    else:
        assert doubt is None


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


def test_eval_reports_the_error_on_the_captures_own_skeleton(tiny_ckpt, tmp_path):
    """own_mpjpe_mm scores the joints the capture puts out (its rotations on the skeleton it
    built); on the recorded bones that is the protocol's MPJPE, on an estimated body it is not."""
    torch.set_num_threads(1)
    inputs = tmp_path / "recs"
    inputs.mkdir()
    _recording(inputs, 50, "a")
    res = {}
    for body in ("recording", "estimate"):
        out = tmp_path / f"{body}.json"
        assert main(["eval", "--checkpoint", str(tiny_ckpt), "--inputs", str(inputs), "--body", body,
                     "--json", str(out)]) == 0
        res[body] = json.loads(out.read_text())
    rec, est = res["recording"], res["estimate"]
    assert rec["own_mpjpe_mm"] == pytest.approx(rec["mpjpe_mm"], rel=1e-4)
    assert rec["per_sequence"][0]["own_pa_mpjpe_mm"] == pytest.approx(rec["pa_mpjpe_mm"], rel=1e-3)
    assert est["bone_err_mm"] > 1 and abs(est["own_mpjpe_mm"] - est["mpjpe_mm"]) > 0.1


def _choices(cmd: str, flag: str):
    sub = build_parser(cmd)._subparsers._group_actions[0].choices[cmd]
    return next(a for a in sub._actions if flag in a.option_strings or a.dest == flag).choices


def test_the_cli_choices_are_the_librarys():
    from diffcap.inference.methods import METHOD_NAMES
    from diffcap.inference.pipeline import MODES, PATHS
    from diffcap.inference.translation import TRANSLATION_MODES
    from diffcap.io.formats import FORMATS
    from diffcap.models.baselines import TRAINABLE_METHODS
    from diffcap.models.config import PRESETS

    for cmd in ("capture", "eval"):
        assert _choices(cmd, "--method") == METHOD_NAMES
        assert _choices(cmd, "--path") == PATHS and _choices(cmd, "--mode") == MODES
        assert _choices(cmd, "--translation") == TRANSLATION_MODES
    for cmd in ("synth", "preprocess", "eval", "benchmark", "train-translation"):
        assert _choices(cmd, "--format") == FORMATS
    assert _choices("train", "--method") == TRAINABLE_METHODS
    assert _choices("train", "--preset") == _choices("train-baselines", "--preset") == tuple(PRESETS)
    assert _choices("serve", "--path") == PATHS


def test_the_cli_accepts_path_fast_int8_and_bench_lists_it():
    from diffcap.inference.bench import BenchSpec, BenchSweep

    for line in ("capture --inputs REC.npz --out OUT.npz --mode stream --path fast-int8",
                 "serve --path fast-int8", "bench realtime --preset tiny --stride 10 --path fast-int8"):
        assert build_parser().parse_args(shlex.split(line)).path == "fast-int8"
    paths = [s.path for s in BenchSweep("realtime", preset="tiny", stride=10).specs(BenchSpec("tiny"))]
    assert paths == ["eager", "fast", "fast-int8"]  # int8: --path int8


def test_train_rejects_an_unknown_condition_before_loading_anything(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:  # a usage error, found while parsing
        main(["train", "--shards", str(tmp_path / "missing"), "--out", str(tmp_path / "run"),
              "--conditions", "clean,foggy"])
    assert e.value.code == 2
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
    try:
        rc = main(["train", "--shards", str(tmp_path / "missing"), "--out", str(tmp_path / "run"), *extra])
    except SystemExit as e:  # refused while parsing
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err
    assert extra[-2] in err and "Traceback" not in err, err
    assert not (tmp_path / "run").exists()


def test_eval_applies_the_saved_refinement_unless_no_refine(tmp_path):
    from diffcap.inference.refine import RefineConfig

    torch.manual_seed(0)
    m = TwoStageModel(ModelConfig.from_preset("tiny"))
    m.capture_defaults = {"refine": RefineConfig(iters=5).to_dict()}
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


def test_capture_in_stream_mode_on_a_scaled_body_records_its_settings(tiny_ckpt, tmp_path):
    torch.set_num_threads(1)
    rec = _recording(tmp_path, 70)
    out = tmp_path / "c.npz"
    assert main(["capture", "--checkpoint", str(tiny_ckpt), "--inputs", str(rec), "--out", str(out),
                 "--mode", "stream", "--body", "height:1.9", "--seed", "3"]) == 0
    with np.load(out) as z:
        meta, joints = json.loads(str(z["meta"])), z["joints"]
    assert joints.shape == (70, 24, 3) and np.isfinite(joints).all()
    assert (meta["mode"], meta["stride"], meta["body"], meta["seed"], meta["source"]) == (
        "stream", 10, "height:1.9", 3, str(rec))


def test_capture_to_bvh_and_a_bad_output_suffix(tiny_ckpt, tmp_path, capsys):
    from diffcap.io.bvh import read_bvh

    rec = _recording(tmp_path, 40)
    assert main(["capture", "--checkpoint", str(tiny_ckpt), "--inputs", str(rec), "--out",
                 str(tmp_path / "c.bvh")]) == 0
    assert read_bvh(tmp_path / "c.bvh").channels.shape[0] == 40
    missing = tmp_path / "no_such_ckpt"  # the suffix is refused before any model loads
    assert main(["capture", "--checkpoint", str(missing), "--inputs", str(rec), "--out",
                 str(tmp_path / "c.txt")]) == 2
    _one_line_error(capsys.readouterr().err, "diffcap capture: error", "c.txt", ".npz")


def test_a_bad_body_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["capture", "--inputs", "x.npz", "--out", "y.npz", "--body", "height:7"])
    assert e.value.code == 2
    assert "--body" in capsys.readouterr().err


def test_synth_seed_is_the_library_sequence_seed(tmp_path):
    from diffcap.data.synthesize import sequence_seed

    write_bvh(make_bvh(frames=30, seed=0), tmp_path / "walk.bvh")
    assert main(["synth", "--data", str(tmp_path / "walk.bvh"), "--format", "bvh", "--seed", "5",
                 "--out", str(tmp_path / "o")]) == 0
    meta = Recording.load(tmp_path / "o" / "walk.npz").meta
    assert meta["sequence_seed"] == sequence_seed("walk", 5) != sequence_seed("walk", 6)


#: Command lines as README.md and docs/*.md give them (placeholders filled in).
DOCUMENTED = """
demo --out DIR
synth --data PATH --format bvh --condition occluded --seed 1 --out DIR
preprocess --data /work/data/data --format bvh --out shards/bn2 --variants 2 --workers 2
train --shards shards/all --out runs/small --preset small --jdm-steps 3000 --pdm-steps 1800 --batch 64 \
    --lr 2e-4 --exclude _youthful_ --save-every 250 --threads 2
train --shards shards/all --out runs/ft1 --init runs/small --jdm-steps 3000 --seed 1 --guidance 6
train --shards S --out CKPT --conditions clean,occluded,out-of-view
eval --data DIR --format bvh --condition noisy:0.02 --method diffcap-no-camera --guidance 3 --no-refine \
    --json OUT
eval --checkpoint src/diffcap/assets/model --data DEV --format bvh --condition clean --imu-noise \
    --method imu-only --json out.json
eval --inputs R --precision int8 --json o.json
eval --inputs R --precision bf16 --translation heuristic --json o.json
train-baselines --shards SHARDS --out DIR
train-translation --shards /work/shards/allc --exclude _youthful_ --out /work/trans/v1 --steps 4000 \
    --threads 1
benchmark --suite paper --quick --data DIR --format bvh --checkpoints DIR --out DIR
capture --inputs REC.npz --out OUT.bvh --picture X.png
capture --inputs /tmp/real/noitom.npz --method diffcap-no-camera --out /tmp/c.npz --picture docs/x.png
capture --inputs REC.npz --out OUT.npz --mode window --body neutral
capture --inputs REC.npz --out OUT.npz --mode stream --body height:1.8 --stride 10
import-imu --ori ori.pt --acc acc.pt --out REC.npz
import-imu --raw take.csv --calibration calib.json --keypoints take_kp.npz --out take.npz
detect --video F --out kp.npz
detect --camera 0 --max-frames 180 --out jump_kp.npz
record-imu --udp 9000 --seconds 3 --out /tmp/check.csv
record-imu --udp 9000 --seconds 60 --out take.csv --sender-clock
calibrate --align align.csv --align-sensor 5 --pose tpose.csv --camera-align camera.csv --jump jump.csv \
    --jump-keypoints jump_kp.npz --acc-format free --out calib.json
source --imu-udp 9000 --calibration calib.json --camera 0 --server 127.0.0.1:8765
bench realtime --json docs/bench_realtime.json
bench offline --preset shipped --json docs/bench_offline.json
bench realtime --preset paper --stride 10 --path int8
serve --ws-port 8766
serve --host 127.0.0.1 --port 8765 --checkpoint C --stride 10 --path fast --allow-remote --ws-port 9 \
    --seed 0 --threads 0
serve --guidance 6 --no-refine --body height:1.7
serve --translation-checkpoint runs/trans
capture --inputs REC.npz --out OUT.npz --translation-checkpoint runs/trans
train-translation --shards S --out runs/trans --time-reverse 0.25 --seed 1
train --shards S --out CKPT --time-reverse 0.25
replay REC.npz --server 127.0.0.1:8765 --speed max --method diffcap-no-camera --out POSES.npz
render take_capture.npz --out take.gif
"""


@pytest.mark.parametrize("line", [ln for ln in DOCUMENTED.replace("\\\n", "").splitlines() if ln])
def test_documented_command_lines_parse(line):
    args = build_parser().parse_args(shlex.split(line))
    assert args.command == line.split()[0]


def test_serve_and_capture_pass_the_translation_checkpoint_to_the_capture_settings():
    from diffcap.cliargs import from_args
    from diffcap.inference.pipeline import CaptureConfig

    for line in ("serve --translation-checkpoint runs/trans",
                 "capture --inputs R.npz --out O.npz --translation-checkpoint runs/trans"):
        a = build_parser().parse_args(shlex.split(line))
        assert from_args(CaptureConfig, a).translation_checkpoint == "runs/trans", line
    a = build_parser().parse_args(shlex.split("serve"))
    assert from_args(CaptureConfig, a).translation_checkpoint is None


def test_no_option_string_is_defined_twice_in_any_command():
    for name, sub in build_parser()._subparsers._group_actions[0].choices.items():
        strings = [s for a in sub._actions for s in a.option_strings]
        assert len(strings) == len(set(strings)), name


def test_cli_module_stays_small():
    import diffcap.cli

    assert len(Path(diffcap.cli.__file__).read_text().splitlines()) < 250


def test_python_dash_m_runs_the_command_line():
    r = subprocess.run([sys.executable, "-m", "diffcap", "--help"], capture_output=True, text=True,
                       check=True)
    assert r.stdout.startswith("usage: diffcap") and "capture" in r.stdout


# -- diffcap.cliargs --------------------------------------------------------------------------


@dataclass(frozen=True)
class Toy:
    """A config with one field of each kind the command line handles."""

    name: str
    """The required one, in metres."""
    mode: Literal["fast", "slow"] = "fast"
    """How to go: 100 % fast or slow."""
    check: bool = True
    """Check the result."""
    verbose: bool = False
    """Say more."""
    size: int | None = None
    """Items per batch (None: all)."""
    rate: float = 0.5
    count: int = 3
    """How many."""


def _toy_parser(**opts) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_options(p, Toy, **opts)
    return p


def test_fields_become_typed_options_with_their_docstrings_as_help():
    actions = {a.dest: a for a in _toy_parser()._actions}
    assert field_docs(Toy)["name"] == "The required one, in metres."
    assert actions["name"].required and actions["name"].option_strings == ["--name"]
    assert actions["mode"].choices == ("fast", "slow") and actions["mode"].default == "fast"
    assert actions["check"].option_strings == ["--no-check"] and isinstance(actions["check"],
                                                                            argparse._StoreFalseAction)
    assert actions["verbose"].option_strings == ["--verbose"] and isinstance(actions["verbose"],
                                                                             argparse._StoreTrueAction)
    assert actions["size"].type is int and actions["size"].default is None
    assert actions["rate"].type is float and actions["rate"].help == "Toy.rate."  # no docstring
    text = _toy_parser().format_help()
    assert "Items per batch (None: all). (default: None)" in text
    assert "100 % fast" in text and "Turn off: check the result. (default: on)" in text
    assert "Say more. (default: off)" in text


def test_the_namespace_round_trips_to_the_dataclass():
    p = _toy_parser()
    assert from_args(Toy, p.parse_args(["--name", "a"])) == Toy(name="a")
    a = p.parse_args(["--name", "b", "--mode", "slow", "--no-check", "--verbose", "--size", "7",
                      "--rate", "2"])
    assert from_args(Toy, a) == Toy("b", "slow", False, True, 7, 2.0)
    assert from_args(Toy, a, count=9).count == 9  # fixed values win
    with pytest.raises(SystemExit):
        p.parse_args(["--name", "a", "--mode", "medium"])


def test_per_command_overrides():
    def positive(text: str) -> int:
        if int(text) <= 0:
            raise ValueError(f"count must be positive, got {text}")
        return int(text)

    p = _toy_parser(name=Opt(positional=True), mode=Opt(default="slow", aliases=("--speed",)),
                    size=Opt(required=True), count=Opt(type=checked(positive)))
    a = p.parse_args(["x", "--speed", "fast", "--size", "2", "--count", "4"])
    assert from_args(Toy, a) == Toy("x", "fast", size=2, count=4)
    assert from_args(Toy, p.parse_args(["x", "--size", "1"])).mode == "slow"
    for bad in (["x"], ["x", "--size", "1", "--count", "0"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)


def test_unknown_fields_and_unsupported_types_are_refused():
    @dataclass
    class Listy:
        names: tuple[str, ...] = ()

    with pytest.raises(TypeError, match="no field"):
        _toy_parser(nmae=Opt())
    with pytest.raises(TypeError, match="type= parser"):
        add_options(argparse.ArgumentParser(), Listy)
    p = argparse.ArgumentParser()
    add_options(p, Listy, names=Opt(type=lambda s: tuple(s.split(","))))
    assert from_args(Listy, p.parse_args(["--names", "a,b"])) == Listy(("a", "b"))
