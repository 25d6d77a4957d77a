"""``capture.rest_directions`` and ``capture.rest_lengths``: a run from scratch stores its rigs' rest
directions and mean bone lengths itself, each dataset counted once; a fine-tune keeps its start's;
the tool writes the same entries."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from tests.tool_module import load_tool
from tests.train.test_train import write_walk_shards

from diffcap.errors import InputError
from diffcap.inference.body_estimate import rest_directions, rest_lengths
from diffcap.models.checkpoint import load_checkpoint
from diffcap.train.dataset import ShardDataset
from diffcap.train.loop import TrainConfig, Trainer
from diffcap.train.rest_directions import capture_entry, dataset_sums, mean_directions, mean_lengths


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)  # the pelvis's zero stays 0


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    """Three walks; walk_01's bones turned 90 degrees about X and twice as long, walk_02 longer:
    the mean depends on the per-shard unit vectors and on the frame weights."""
    folder = tmp_path_factory.mktemp("rd") / "shards"
    write_walk_shards(folder, range(2), seconds=2.0)
    write_walk_shards(folder, range(2, 3), seconds=3.0)
    with np.load(folder / "walk_01.npz") as z:
        arrays = {k: z[k] for k in z.files}
    turn = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    arrays["rest_offsets"] = 2.0 * arrays["rest_offsets"] @ turn.T
    np.savez(folder / "walk_01.npz", **arrays)
    return folder


def _expected(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Frame-weighted mean of the shards' unit rest offsets and of their lengths (one dataset),
    written out here."""
    acc, lengths, frames = np.zeros((24, 3)), np.zeros(24), 0
    for f in sorted(folder.glob("*.npz")):
        with np.load(f) as z:
            off, n = z["rest_offsets"].astype(np.float64), len(z["joints_root"])
        acc += _unit(off) * n
        lengths += np.linalg.norm(off, axis=-1) * n
        frames += n
    out = _unit(acc)
    out[0] = 0.0
    return out, lengths / frames


def _train(shards: Path, out: Path, **over) -> Trainer:
    torch.set_num_threads(1)
    cfg = TrainConfig(shards=str(shards), out=str(out), preset="tiny", jdm_steps=1, pdm_steps=1, batch=2,
                      save_every=10, device="cpu", threads=1, seed=0, **over)
    trainer = Trainer(cfg)
    trainer.run()
    return trainer


def test_a_run_from_scratch_saves_its_rigs_rest_directions(shards, tmp_path):
    _train(shards, tmp_path / "run", exclude="walk_02")
    header = json.loads((tmp_path / "run" / "checkpoint" / "config.json").read_text())
    got = np.asarray(header["capture"]["rest_directions"])
    kept = tmp_path / "kept"
    kept.mkdir()
    for f in sorted(shards.glob("walk_0[01].npz")):
        shutil.copy(f, kept / f.name)
    want_dirs, want_len = _expected(kept)
    np.testing.assert_allclose(got, want_dirs, atol=2e-6)
    np.testing.assert_allclose(header["capture"]["rest_lengths"], want_len, atol=2e-6)
    assert header["capture"]["rest_lengths"][0] == 0.0
    assert header["capture"]["rest_directions_from"] == {
        "datasets": {".": sum(len(np.load(f)["joints_root"]) for f in kept.glob("*.npz"))},
        "exclude": "walk_02"}
    # the pipeline reads it back (a unit vector per bone, the pelvis's row zero)
    m = load_checkpoint(tmp_path / "run" / "checkpoint")
    d = rest_directions(m.capture_defaults["rest_directions"], "x")
    assert d[0].tolist() == [0.0, 0.0, 0.0] and np.allclose(np.linalg.norm(d[1:], axis=-1), 1.0)
    np.testing.assert_allclose(rest_lengths(m.capture_defaults["rest_lengths"], "x"), want_len, atol=2e-6)


def test_each_dataset_counts_once_whatever_its_frames():
    """Two datasets whose bones point 90 degrees apart: the mean lies half-way between them,
    not next to the one with 100 times the frames."""
    up, side, fwd = (np.tile(v, (24, 1)) for v in ([0.0, 0.2, 0.0], [0.6, 0.0, 0.0], [0.0, 0.0, 0.3]))
    # within a dataset each shard's unit directions weigh by its frames: (0.1, 0.9, 0) unit
    sums = dataset_sums([("/d/big/a.bvh", up, 900), ("/d/big/b.bvh", side, 100),
                         ("/d/small/c.bvh", fwd, 20)])
    assert {k: s.frames for k, s in sums.items()} == {"big": 1000, "small": 20}
    # lengths: frame-weighted within "big" (0.9 * 0.2 + 0.1 * 0.6 = 0.24), then each dataset once
    np.testing.assert_allclose(mean_lengths(sums)[1:], (0.24 + 0.3) / 2, atol=1e-12)
    assert mean_lengths(sums)[0] == 0.0
    big = np.array([0.1, 0.9, 0.0]) / np.linalg.norm([0.1, 0.9, 0.0])
    want = (big + [0.0, 0.0, 1.0]) / np.linalg.norm(big + [0.0, 0.0, 1.0])
    mean = mean_directions(sums)
    np.testing.assert_allclose(mean[1:], np.tile(want, (23, 1)), atol=1e-12)
    assert mean[0].tolist() == [0.0, 0.0, 0.0]
    entry = capture_entry(sums, None)
    assert entry["rest_directions_from"] == {"datasets": {"big": 1000, "small": 20}, "exclude": None}
    with pytest.raises(ValueError, match="no shard"):
        dataset_sums([])
    with pytest.raises(ValueError, match=r"c\.bvh: rest offsets must be 24"):
        dataset_sums([("/d/small/c.bvh", fwd[:23], 20)])
    # relative and absolute sources of the same folders group together
    rel = dataset_sums([("big/a.bvh", up, 900), (str(Path("big/b.bvh").resolve()), side, 100),
                        ("small/c.bvh", fwd, 20)])
    assert {k: s.frames for k, s in rel.items()} == {"big": 1000, "small": 20}


def test_a_fine_tune_keeps_its_starts_rest_directions(shards, tmp_path):
    """``init`` (and ``distill``'s teacher) carry the start's entry: the networks' rotations are
    still relative to the rigs it was learned on."""
    _train(shards, tmp_path / "base")
    start = tmp_path / "base" / "checkpoint"
    header = json.loads((start / "config.json").read_text())
    turned = [[0.0, 0.0, 0.0]] + [[1.0, 0.0, 0.0]] * 23
    header["capture"]["rest_directions"] = turned
    (start / "config.json").write_text(json.dumps(header))
    _train(shards, tmp_path / "ft", init=str(start))
    saved = json.loads((tmp_path / "ft" / "checkpoint" / "config.json").read_text())["capture"]
    assert saved["rest_directions"] == turned and saved["rest_lengths"] == header["capture"]["rest_lengths"]
    assert "rest_lengths_from" not in saved
    # a start with directions but no lengths (a checkpoint of before session 26): its directions
    # kept, the lengths of these shards added, and where they came from said
    del header["capture"]["rest_lengths"]
    (start / "config.json").write_text(json.dumps(header))
    _train(shards, tmp_path / "ft2", init=str(start))
    saved = json.loads((tmp_path / "ft2" / "checkpoint" / "config.json").read_text())["capture"]
    assert saved["rest_directions"] == turned
    assert saved["rest_directions_from"] == header["capture"]["rest_directions_from"]
    assert saved["rest_lengths"] == ShardDataset(str(shards)).rest_directions()["rest_lengths"]
    assert saved["rest_lengths_from"]["datasets"] == {".": sum(len(np.load(f)["joints_root"])
                                                               for f in shards.glob("*.npz"))}


def test_the_tool_writes_what_training_stores(shards, tmp_path):
    tool = load_tool("rest_directions")
    _train(shards, tmp_path / "run")
    ckpt = tmp_path / "run" / "checkpoint"
    header = json.loads((ckpt / "config.json").read_text())
    keys = ("rest_directions", "rest_lengths", "rest_directions_from")
    for k in keys:
        del header["capture"][k]
    (ckpt / "config.json").write_text(json.dumps(header))
    assert tool.main(["--shards", str(shards), "--write", str(ckpt)]) == 0
    written = json.loads((ckpt / "config.json").read_text())["capture"]
    assert {k: written[k] for k in keys} == ShardDataset(str(shards)).rest_directions()


def test_a_shard_with_malformed_rest_offsets_is_named(shards, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    with np.load(shards / "walk_00.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["rest_offsets"] = arrays["rest_offsets"][:23]
    np.savez(bad / "walk_bad.npz", **arrays)
    with pytest.raises(InputError, match=r"walk_bad.*rest_offsets.*\(23, 3\)"):
        ShardDataset(str(bad))
