import json

import pytest
import torch
from PIL import Image

from diffcap.demo import run_demo
from diffcap.models.checkpoint import save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.shipped import SHIPPED
from diffcap.models.two_stage import TwoStageModel


def test_demo_writes_report_animation_and_plot(tmp_path):
    torch.manual_seed(0)
    ckpt = save_checkpoint(TwoStageModel(ModelConfig.from_preset("tiny")), tmp_path / "ckpt")
    report = run_demo(tmp_path / "out", checkpoint=str(ckpt), seconds=2.0)
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["results"] == report["results"]
    rows = {(r["condition"], r["method"]) for r in report["results"]}
    assert rows == {(c, m) for c in ("clean", "occluded") for m in ("diffcap", "diffcap-no-camera")}
    for r in report["results"]:
        assert r["mpjpe_mm"] > 0 and r["pa_mpjpe_mm"] > 0
    gif = Image.open(tmp_path / "out" / "capture.gif")
    assert gif.n_frames > 5
    assert Image.open(tmp_path / "out" / "error.png").size[0] > 400


@pytest.mark.skipif(not (SHIPPED / "config.json").exists(), reason="no shipped model in this tree")
def test_shipped_model_loads_and_beats_an_untrained_one(tmp_path):
    report = run_demo(tmp_path / "out", seconds=4.0)
    torch.manual_seed(0)
    untrained = save_checkpoint(TwoStageModel(ModelConfig.from_preset("tiny")), tmp_path / "ckpt")
    base = run_demo(tmp_path / "base", checkpoint=str(untrained), seconds=4.0)
    for r, b in zip(report["results"], base["results"], strict=True):
        assert r["mpjpe_mm"] < 0.7 * b["mpjpe_mm"], (r, b)
