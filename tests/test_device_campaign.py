"""tools/device_campaign.py: the data cut into parts that fit a call, put together again there,
shards and a budgeted training run, the checkpoint back in pieces and reassembled here — on the
CPU, with a toy archive in place of the shared data and a scratch git repository as the tree."""

from __future__ import annotations

import json
import subprocess
import tarfile

import pytest
import torch

from bvh_factory import make_bvh
from diffcap.io.bvh import write_bvh
from diffcap.models.checkpoint import load_checkpoint
from tool_module import load_tool

TINY = [
    "--preset",
    "tiny",
    "--jdm-steps",
    "3",
    "--pdm-steps",
    "2",
    "--batch",
    "4",
    "--save-every",
    "100",
    "--device",
    "cpu",
    "--threads",
    "1",
]


def test_parts_cover_every_byte_once_in_order_and_fit_a_call():
    dc = load_tool("device_campaign")
    sizes = [("a", 10), ("b", 25), ("c", 5)]
    parts = dc.plan_parts(sizes, room=12)
    assert all(sum(n for _, _, n in p) <= 12 for p in parts) and len(parts) == 4
    for name, size in sizes:
        spans = [(o, n) for p in parts for f, o, n in p if f == name]
        assert spans[0][0] == 0 and sum(n for _, n in spans) == size
        assert all(o1 + n1 == o2 for (o1, n1), (o2, _) in zip(spans, spans[1:], strict=False))  # contiguous
    with pytest.raises(ValueError, match="no room"):
        dc.plan_parts(sizes, room=0)


@pytest.fixture()
def staged(tmp_path):
    """A scratch repository (the tree that travels) and a shared-data folder with one toy source."""
    dc = load_tool("device_campaign")
    repo, data = tmp_path / "repo", tmp_path / "shared"
    repo.mkdir()
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    (repo / "README.md").write_text("tree\n")
    clips = tmp_path / "clips"
    clips.mkdir()
    for i in range(2):
        write_bvh(make_bvh(frames=90, seed=i), clips / f"take_{i}.bvh")
    (data / "toy").mkdir(parents=True)
    with tarfile.open(data / "toy" / "toy.tar.xz", "w:xz") as tar:
        tar.add(clips, arcname="toy")
    size = (data / "toy" / "toy.tar.xz").stat().st_size
    # a call's limit that leaves room for a third of the archive: it travels in three parts or more
    limit = dc.MARGIN_BYTES + dc.MANIFEST_BYTES + dc.tree_bytes(repo) + dc.pylib_bytes() + size // 3
    manifest = dc.pack(data, repo=repo, limit=limit, sources=(("toy", "toy.tar.xz", "toy"),))
    return dc, repo, manifest


def test_a_campaign_travels_in_parts_trains_and_comes_back_whole(staged, tmp_path, monkeypatch):
    dc, repo, manifest = staged
    assert len(manifest["parts"]) >= 3
    assert "/.device/" in (repo / ".git" / "info" / "exclude").read_text()  # carried, never committed
    calls = manifest["calls"]
    assert [c["command"].split()[2] for c in calls] == ["stash"] * (len(calls) - 1) + ["train"]
    assert all(
        c["carry"] == [f".device/{p}", ".device/pylib", ".device/manifest.json"]
        for c, p in zip(calls, manifest["parts"], strict=True)
    )  # every part checked as it lands
    assert all(dc.stash(p, repo) == [] for p in manifest["parts"][:-1])  # the first checks the imports
    out = tmp_path / "OUT"
    monkeypatch.setattr(dc, "PIECE_BYTES", 600 * 2**10)  # the checkpoint comes back in several pieces
    summary = dc.train(5.0, TINY, repo=repo, out=out, workers=1, reserve_minutes=0.0, shape_sources=("toy",))
    assert len(summary["files"]["pieces"]) >= 2 and summary["finished"]
    made = sorted(f.name for f in (repo / ".device" / "work" / "shards" / "all").glob("*.npz"))
    assert set(dc.SHAPE_SOURCES) <= {short for *_, short in dc.SOURCES}  # names the campaign's sources
    bodies = ("", "_shape1")  # each clip and its mirror image also on a generated body
    assert made == sorted(f"take_{i}{m}{b}.npz" for i in range(2) for m in ("", "_mirror") for b in bodies)
    sent = sorted(p.name for p in out.iterdir())
    assert len(sent) <= 8 and all((out / n).stat().st_size <= 16 * 2**20 for n in sent)  # what a call returns
    logs = [json.loads(line) for line in (out / "loss.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in logs] == ["jdm", "pdm"] and logs[-1]["step"] == 5
    assert json.loads((out / "train_config.json").read_text())["exclude"] == dc.EXCLUDE
    assert summary["stage_minutes"] > 2
    ckpt = dc.fetch(out, tmp_path / "back")
    model = load_checkpoint(ckpt)
    assert model.config.jdm.latent_dim > 0
    assert all(torch.isfinite(v).all() for v in model.state_dict().values())


def test_a_missing_or_damaged_part_is_named_before_anything_is_spent(staged, tmp_path):
    dc, repo, manifest = staged
    first, second = manifest["parts"][0], manifest["parts"][1]
    piece = next((repo / ".device" / first).iterdir())
    piece.write_bytes(piece.read_bytes()[:-1] + b"\0")
    for f in (repo / ".device" / second).iterdir():
        f.unlink()
    (repo / ".device" / second).rmdir()
    with pytest.raises(SystemExit, match=f"{first}/{piece.name}.*{second} \\(the whole part\\)"):
        dc.train(5.0, TINY, repo=repo, out=tmp_path / "OUT", workers=1, reserve_minutes=0.0)
    assert not (tmp_path / "OUT" / "campaign.json").exists()
    assert dc.check_part(second, repo) == [f".device/{second} (the whole part)"]
    # a later part's call sees that an earlier part has gone (the machine went back between calls)
    third = manifest["parts"][2]
    assert f".device/{second} (the whole part)" in dc.stash(third, repo)
    assert f".device/{first}/{piece.name}" in dc.stash(third, repo)
    (repo / ".device" / "manifest.json").unlink()
    with pytest.raises(SystemExit, match="manifest.json: missing"):
        dc.stash(first, repo)


def test_fetch_refuses_a_piece_that_changed_on_the_way(staged, tmp_path):
    dc, repo, _ = staged
    out = tmp_path / "OUT"
    dc.train(5.0, TINY, repo=repo, out=out, workers=1, reserve_minutes=0.0)
    piece = out / "model.safetensors.part00"
    piece.write_bytes(b"x" + piece.read_bytes()[1:])
    with pytest.raises(SystemExit, match="part00: missing or damaged"):
        dc.fetch(out, tmp_path / "back")
