"""``diffcap train`` under torchrun: two CPU ranks (gloo) really train together, rank 0 writes;
DiffCap and a baseline alike, since both go through the one training engine."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bvh_factory import make_bvh
from diffcap.io.bvh import write_bvh
from diffcap.models.baselines import load_method
from diffcap.models.checkpoint import load_checkpoint, save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel
from diffcap.train.dataset import ShardDataset
from diffcap.train.loop import TrainConfig, Trainer
from diffcap.train.preprocess import PreprocessConfig, preprocess

pytestmark = pytest.mark.skipif(not torch.distributed.is_available() or
                                not torch.distributed.is_gloo_available(), reason="needs gloo")

TRAIN_ARGS = ["--preset", "tiny", "--jdm-steps", "6", "--pdm-steps", "4", "--batch", "4", "--lr", "1e-3",
              "--device", "cpu", "--threads", "1", "--save-every", "5"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_state(shards: Path, out: Path) -> dict[str, torch.Tensor]:
    """A step-0 run folder, so that every run below starts from the same weights."""
    torch.manual_seed(0)
    model = TwoStageModel(ModelConfig.from_preset("tiny", stats=ShardDataset(shards).stats()))
    save_checkpoint(model, out / "checkpoint")
    torch.save({"step": 0,
                "opt_jdm": torch.optim.AdamW(model.jdm.parameters(), lr=1e-3, weight_decay=0.0).state_dict(),
                "opt_pdm": torch.optim.AdamW(model.pdm.parameters(), lr=1e-3, weight_decay=0.0).state_dict()},
               out / "train_state.pt")
    return {k: v.clone() for k, v in model.state_dict().items()}


def _train(shards: Path, out: Path, nproc: int, args: list[str] = TRAIN_ARGS) -> subprocess.CompletedProcess:
    launcher = ([sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}",
                 f"--master_port={_free_port()}"] if nproc > 1 else [sys.executable])
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run([*launcher, "-m", "diffcap", "train", "--shards", str(shards), "--out", str(out),
                           *args], env=env, capture_output=True, text=True, timeout=180)


def _differs(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], prefix: str) -> bool:
    return any(not torch.equal(a[k], b[k]) for k in a if k.startswith(prefix))


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    src = tmp_path_factory.mktemp("bvh")
    for i in range(2):
        write_bvh(make_bvh(frames=90, seed=i), src / f"take_{i}.bvh")
    out = tmp_path_factory.mktemp("shards")
    summary = preprocess(PreprocessConfig(data=str(src), format="bvh", out=str(out), variants=1, workers=1))
    assert summary["errors"] == 0
    return out


def test_two_ranks_train_one_model(shards, tmp_path):
    torch.set_num_threads(1)
    ddp_out, ref_out = tmp_path / "ddp", tmp_path / "single"
    init = _start_state(shards, ddp_out)
    assert _start_state(shards, ref_out).keys() == init.keys()

    proc = _train(shards, ddp_out, nproc=2)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr

    ddp = load_checkpoint(ddp_out / "checkpoint").state_dict()
    assert torch.load(ddp_out / "train_state.pt", weights_only=True)["step"] == 10
    assert _differs(ddp, init, "jdm.") and _differs(ddp, init, "pdm.")
    assert all(torch.isfinite(v).all() for v in ddp.values())
    logs = [json.loads(line) for line in (ddp_out / "loss.jsonl").read_text().splitlines()]
    # one writer (rank 0), not two ranks each thinking it is 0; each stage's last steps logged
    assert [(r["step"], r["stage"]) for r in logs] == [(6, "jdm"), (10, "pdm")]
    assert all(np.isfinite(r["loss"]) for r in logs)
    assert json.loads((ddp_out / "train_config.json").read_text())["jdm_steps"] == 6

    # One process from the same start draws rank 0's batches: it ends elsewhere only because
    # DDP averaged rank 1's gradients into every step.
    proc = _train(shards, ref_out, nproc=1)
    assert proc.returncode == 0, proc.stderr[-3000:]
    single = load_checkpoint(ref_out / "checkpoint").state_dict()
    # (a single-process run is exactly reproducible, so the difference below is not noise)
    again_out = tmp_path / "again"
    _start_state(shards, again_out)
    cfg = TrainConfig(shards=str(shards), out=str(again_out), preset="tiny", jdm_steps=6, pdm_steps=4,
                      batch=4, lr=1e-3, save_every=5, device="cpu", threads=1)
    trainer = Trainer(cfg)
    trainer.run()
    again = trainer.model.state_dict()
    assert not _differs(again, single, ""), "single-process training is not reproducible"
    assert _differs(ddp, single, "jdm.") and _differs(ddp, single, "pdm.")


def test_a_baseline_trains_on_two_ranks_too(shards, tmp_path):
    args = ["--method", "imu-only", *TRAIN_ARGS]  # a fresh model from --seed 0 in every run
    ddp_out, ref_out = tmp_path / "ddp", tmp_path / "single"
    proc = _train(shards, ddp_out, nproc=2, args=args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = _train(shards, ref_out, nproc=1, args=args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    logs = [json.loads(line) for line in (ddp_out / "loss.jsonl").read_text().splitlines()]
    assert [(r["step"], r["stage"]) for r in logs] == [(6, "net")]  # --jdm-steps: the baseline's steps
    assert torch.load(ddp_out / "train_state.pt", weights_only=True)["step"] == 6
    ddp, single = (load_method(p / "checkpoint").state_dict() for p in (ddp_out, ref_out))
    assert load_method(ddp_out / "checkpoint").method == "imu-only"
    assert all(torch.isfinite(v).all() for v in ddp.values())
    assert _differs(ddp, single, "net."), "rank 1's gradients were not averaged in"


def test_two_ranks_end_a_stage_out_of_minutes_at_the_same_step(shards, tmp_path):
    """``--stage-minutes``: rank 0's clock decides for both ranks (a rank that stopped a step
    earlier than the other would leave it waiting in an all-reduce for ever)."""
    out = tmp_path / "budget"
    _start_state(shards, out)
    args = list(TRAIN_ARGS)
    args[args.index("--jdm-steps") + 1], args[args.index("--pdm-steps") + 1] = "400", "300"
    proc = _train(shards, out, nproc=2, args=[*args, "--stage-minutes", "0.002"])  # 0.12 s a stage
    assert proc.returncode == 0, proc.stderr[-3000:]
    logs = [json.loads(line) for line in (out / "loss.jsonl").read_text().splitlines()]
    cuts = [r for r in logs if r.get("cut")]
    assert [r["stage"] for r in cuts] == ["jdm", "pdm"], logs
    assert cuts[0]["step"] < 400 < cuts[1]["step"] < 700
    assert torch.load(out / "train_state.pt", weights_only=True)["step"] == 700
