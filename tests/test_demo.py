import gzip
import json
from importlib.resources import files

import numpy as np
import pytest
import torch
from PIL import Image

from diffcap.demo import DEMO_CLIP, demo_asset, demo_clip_info, load_demo_motion, run_demo, unpack_demo_clip
from diffcap.io.formats import load_sequences
from diffcap.models.checkpoint import save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.shipped import SHIPPED
from diffcap.models.two_stage import TwoStageModel

CITATION = "CMU Graphics Lab Motion Capture Database, mocap.cs.cmu.edu"


def test_shipped_clip_loads_from_package_resources(tmp_path):
    res = demo_asset(".bvh.gz")
    assert res.is_file() and len(res.read_bytes()) < 300_000
    info = demo_clip_info()
    assert info["citation"] == CITATION and info["subject"] == 14 and info["clip"] in DEMO_CLIP
    attribution = (files("diffcap") / "assets" / "demo" / "ATTRIBUTION.md").read_text(encoding="utf-8")
    assert CITATION in attribution and info["clip"] in attribution
    bvh = unpack_demo_clip(tmp_path)
    assert bvh.read_bytes() == gzip.decompress(res.read_bytes())
    stem, seq = load_demo_motion(bvh)
    assert stem == DEMO_CLIP and seq.meta["joint_map"] == "cmu_daz" and seq.fps == 60.0
    assert abs(len(seq) / seq.fps - info["seconds"]) < 1e-6
    # The file as `diffcap synth --format bvh` reads it, less the calibration T-pose of frame 0.
    _, whole = next(load_sequences(bvh, "bvh"))
    assert len(whole) == len(seq) + 1 and torch.equal(whole.local_rot[1:], seq.local_rot)
    pose0 = whole.joints()[0] - whole.joints()[0, :1]
    arms = pose0[20:22, 0].abs()  # wrists out to the sides in the T-pose, not in the motion
    assert (arms > 0.5).all() and (seq.joints()[:, 20:22, 0] - seq.joints()[:, :1, 0]).abs().mean() < 0.5
    short = load_demo_motion(bvh, seconds=2.0)[1]
    assert len(short) == 120 and torch.equal(short.local_rot, seq.local_rot[:120])


def test_demo_writes_report_animation_and_plot(tmp_path):
    torch.manual_seed(0)
    ckpt = save_checkpoint(TwoStageModel(ModelConfig.from_preset("tiny")), tmp_path / "ckpt")
    report = run_demo(tmp_path / "out", checkpoint=str(ckpt), seconds=2.0, every=10)
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["results"] == report["results"]
    assert {"checkpoint", "motion", "frames", "fps", "keypoints", "body", "files", "capture"} <= set(saved)
    assert saved["capture"]["method"] == "diffcap" and saved["capture"]["hinges"] is True  # the default
    assert saved["capture"]["imu_lock"] is True
    assert saved["motion"] == DEMO_CLIP and saved["frames"] == 120
    assert saved["source"]["citation"] == CITATION and saved["source"]["clip"] in DEMO_CLIP
    assert saved["source"]["retargeting"]["joint_map"] == "cmu_daz"
    rows = {(r["condition"], r["method"]) for r in report["results"]}
    assert rows == {(c, m) for c in ("clean", "occluded") for m in ("diffcap", "diffcap-no-camera")}
    for r in report["results"]:
        assert r["mpjpe_mm"] > 0 and r["pa_mpjpe_mm"] > 0
    gif = Image.open(tmp_path / "out" / saved["files"]["animation"])
    assert gif.n_frames == 12 and gif.size[0] >= 1000
    still = Image.open(tmp_path / "out" / saved["files"]["still"])
    assert still.size == gif.size
    # Not a blank figure: the palette's colours of truth (grey), capture and keypoints are drawn.
    assert len(np.unique(np.asarray(still))) > 20
    assert Image.open(tmp_path / "out" / saved["files"]["error_plot"]).size[0] > 400
    assert (tmp_path / "out" / saved["files"]["motion_bvh"]).stat().st_size > 100_000


def test_demo_keeps_the_procedural_walk(tmp_path):
    torch.manual_seed(0)
    ckpt = save_checkpoint(TwoStageModel(ModelConfig.from_preset("tiny")), tmp_path / "ckpt")
    report = run_demo(tmp_path / "out", checkpoint=str(ckpt), seconds=1.5, procedural=True, every=15)
    assert report["source"]["kind"] == "procedural" and report["frames"] == 90
    assert Image.open(tmp_path / "out" / "capture.gif").n_frames == 6


@pytest.mark.skipif(not (SHIPPED / "config.json").exists(), reason="no shipped model in this tree")
def test_shipped_model_loads_and_beats_an_untrained_one(tmp_path):
    report = run_demo(tmp_path / "out", seconds=4.0, every=60)
    torch.manual_seed(0)
    untrained = save_checkpoint(TwoStageModel(ModelConfig.from_preset("tiny")), tmp_path / "ckpt")
    base = run_demo(tmp_path / "base", checkpoint=str(untrained), seconds=4.0, every=60)
    for r, b in zip(report["results"], base["results"], strict=True):
        assert r["mpjpe_mm"] < 0.7 * b["mpjpe_mm"], (r, b)
