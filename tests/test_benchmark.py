"""``diffcap benchmark`` and ``diffcap train-baselines`` on a tiny generated dataset."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import torch

from bvh_factory import make_bvh
from diffcap.cli import main
from diffcap.io.bvh import write_bvh
from diffcap.models.baselines import BASELINE_METHODS, BaselineConfig, build_baseline, save_method_checkpoint
from diffcap.models.checkpoint import save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel


def _data(tmp_path, n=2, frames=90):
    d = tmp_path / "data"
    d.mkdir()
    for i in range(n):
        write_bvh(make_bvh(frames=frames, seed=i), d / f"take_{i}.bvh")
    return d


def _checkpoints(tmp_path, skip=()):
    torch.manual_seed(0)
    root = tmp_path / "ck"
    # Sampled like the shipped model (2 trailing PDM steps), not as the paper: the steps table
    # must still run the paper's K official steps, K = 5 included.
    tiny = ModelConfig.from_preset("tiny")
    shipped_like = replace(tiny.sampler, num_steps=2, spacing="trailing", jdm_spacing="official",
                           guidance=2.0, guided_steps=1)
    tiny = replace(tiny, sampler=shipped_like)
    save_checkpoint(TwoStageModel(tiny), root / "diffcap" / "checkpoint")
    for m in BASELINE_METHODS:
        if m not in skip:
            model = build_baseline(BaselineConfig.from_preset(m, "tiny"))
            save_method_checkpoint(model, root / m / "checkpoint")
    return root


def test_quick_benchmark_writes_every_table_result_and_plot(tmp_path, capsys):
    torch.set_num_threads(1)
    data, ck, out = _data(tmp_path), _checkpoints(tmp_path, skip=("vision-only",)), tmp_path / "out"
    assert main(["benchmark", "--quick", "--data", str(data), "--format", "bvh", "--checkpoints", str(ck),
                 "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["skipped"] == {"vision-only": res["skipped"]["vision-only"]}  # the one not trained
    assert "train-baselines" in res["skipped"]["vision-only"]
    assert res["sequences"]["clean"] == 2
    runs = {(r["table"], r["method"], r["condition"], r["steps"], r["stride"]): r["metrics"]
            for r in res["runs"] if not r["refine"]}
    refined = {(r["table"], r["condition"]): r["metrics"] for r in res["runs"] if r["refine"]}
    # DiffCap refined on the keypoints: every condition of Table 1 and every sigma of Table 7,
    # recorded with the refinement it applied (the tables' DiffCap is the diffusion output alone).
    conditions = ("clean", "occluded", "out-of-view")
    assert set(refined) == {("methods", c) for c in conditions} | {("sigma", "noisy:0.1")}
    assert all(m["refine"] is not None for m in refined.values())
    assert runs[("methods", "diffcap", "clean", 5, 30)]["refine"] is None
    # the paper's tables compare the networks' output: DiffCap's sensed-bone steps are left out
    assert all(r["metrics"]["imu_lock"] is False and r["metrics"]["hinges"] is False for r in res["runs"])
    plain_clean = runs[("methods", "diffcap", "clean", 5, 30)]
    assert refined[("methods", "clean")]["mpjpe_mm"] != plain_clean["mpjpe_mm"]
    for m in ("diffcap", "diffcap-no-camera", "imu-only", "robustcap-style"):
        for c in ("clean", "occluded", "out-of-view"):
            assert math.isfinite(runs[("methods", m, c, 5, 30)]["mpjpe_mm"])
    for m in ("one-stage", "both-as-condition", "both-as-sequence", "no-diffusion"):
        assert ("methods", m, "clean", 5, 30) in runs and ("methods", m, "out-of-view", 5, 30) not in runs
    assert ("steps", "diffcap", "occluded", 1, 30) in runs and ("stride", "diffcap", "clean", 5, 10) in runs
    assert ("sigma", "robustcap-style", "noisy:0.1", 5, 30) in runs
    assert runs[("methods", "diffcap", "clean", 5, 30)]["timesteps"] == [999, 499]
    for k, ts in ((1, [0]), (5, [800, 600, 400, 200, 0])):
        row = runs[("steps", "diffcap", "clean", k, 30)]
        assert row["timesteps"] == row["jdm_timesteps"] == ts and row["guided_steps"] == k
    # DDIM steps change the result of the same model on the same data.
    assert runs[("steps", "diffcap", "clean", 1, 30)] != runs[("methods", "diffcap", "clean", 5, 30)]
    report = (out / "report.md").read_text()
    for k in range(1, 8):
        assert f"Table {k}:" in report
    assert "two-stage better than one-stage under clean: " in report
    assert "| diffcap + refinement |" in report and "(ours) keypoint refinement under clean: " in report
    assert "| vision-only | – | – | – |" in report  # skipped, shown as missing, not invented
    assert "Keypoints: `mediapipe-studio`" in report and "body the poses were built on: `estimate`" in report
    for png in ("methods.png", "sigma.png"):
        assert (out / png).stat().st_size > 5000
    assert "DiffCap best of the main methods under clean" in capsys.readouterr().out


def test_train_baselines_trains_each_method_into_its_folder(tmp_path, capsys):
    torch.set_num_threads(1)
    data = _data(tmp_path, n=1, frames=80)
    shards = tmp_path / "shards"
    assert main(["preprocess", "--data", str(data), "--format", "bvh", "--out", str(shards),
                 "--workers", "1"]) == 0
    out = tmp_path / "baselines"
    args = ["train-baselines", "--shards", str(shards), "--out", str(out), "--methods", "imu-only,one-stage",
            "--steps", "2", "--batch", "4", "--preset", "tiny", "--device", "cpu"]
    assert main(args) == 0
    for m in ("imu-only", "one-stage"):
        cfg = json.loads((out / m / "checkpoint" / "config.json").read_text())
        assert cfg["method"] == m
    assert main(args) == 0  # again: kept, not retrained
    assert "exists, skipped" in capsys.readouterr().out
    assert main([*args[:6], "imu-only,teleport", *args[7:]]) == 2  # an unknown method is named
