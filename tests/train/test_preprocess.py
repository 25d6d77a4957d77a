"""Preprocessing a BVH folder into training shards: one shard per good file, bad files reported, resumable."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bvh_factory import make_bvh
from diffcap.indices import MIRROR_JOINTS
from diffcap.io.bvh import format_bvh, write_bvh
from diffcap.io.bvh_motion import load_bvh
from diffcap.train.preprocess import PreprocessConfig, preprocess

GOOD = ("walk_a", "walk_b", "walk_c")


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bvh")
    for i, stem in enumerate(GOOD):
        sub = root / ("nested" if i == 2 else "")
        sub.mkdir(exist_ok=True)
        write_bvh(make_bvh(frames=90, seed=i), sub / f"{stem}.bvh")
    text = format_bvh(make_bvh(frames=90, seed=9))
    (root / "broken.bvh").write_text(text[: int(len(text) * 0.7)])  # cut inside the MOTION data
    (root / "readme.txt").write_text("not a source file")
    return root


@pytest.fixture(scope="module")
def run1(sources, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("shards")
    summary = preprocess(PreprocessConfig(data=str(sources), format="bvh", out=str(out), workers=1))
    return out, summary


def _shards(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob("*.npz"))


def test_one_shard_per_good_file_and_the_bad_one_reported(run1):
    out, summary = run1
    assert _shards(out) == [f"{s}.npz" for s in GOOD]
    assert summary["files"] == 4 and summary["errors"] == 1
    assert summary["frames_written"] > 0
    assert json.loads((out / "preprocess.json").read_text()) == summary
    errors = (out / "errors.txt").read_text().strip().splitlines()
    assert len(errors) == 1
    assert "broken.bvh" in errors[0] and "truncated" in errors[0], errors[0]
    assert not list(out.glob("*.part")) and not list(out.glob(".*"))


def test_shard_keys_and_shapes(run1, sources):
    out, summary = run1
    total = 0
    for stem in GOOD:
        src = next(sources.rglob(f"{stem}.bvh"))
        n = len(load_bvh(src))  # 90 frames at 30 fps, resampled to 60 fps
        assert 170 <= n <= 180
        with np.load(out / f"{stem}.npz") as z:
            meta = json.loads(str(z["meta"]))
            assert meta["name"] == stem and meta["frames"] == n and meta["source"] == str(src)
            assert len(meta["conditions"]) == 2
            for v in (0, 1):
                assert z[f"imu_{v}"].shape == (n, 72)
                assert z[f"kp_{v}"].shape == (n, 33, 3)
                assert np.isfinite(z[f"imu_{v}"]).all() and np.isfinite(z[f"kp_{v}"]).all()
            assert "imu_2" not in z.files
            assert z["joints_root"].shape == (n, 23, 3)
            assert z["rot6d_root"].shape == (n, 24, 6)
            assert z["gt_local_rot"].shape == (n, 24, 3, 3)
            assert z["rest_offsets"].shape == (24, 3)
            # The two variants are different captures (own camera / condition / noise) of one motion.
            assert not np.array_equal(z["kp_0"], z["kp_1"])
            # Root-frame joints of a real body: within ~1 m of the pelvis, and moving.
            jr = z["joints_root"]
            assert 0.3 < np.abs(jr).max() < 1.2 and jr.std(0).max() > 0.01
        total += 2 * n
    assert summary["frames_written"] == total


def test_rerun_skips_existing_shards(run1, sources):
    out, _ = run1
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")}
    (out / "walk_b.npz").unlink()  # an interrupted run: one shard missing
    summary = preprocess(PreprocessConfig(data=str(sources), format="bvh", out=str(out), workers=1))
    after = {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")}
    assert sorted(after) == sorted(before)
    assert after["walk_a.npz"] == before["walk_a.npz"] and after["walk_c.npz"] == before["walk_c.npz"]
    assert summary["errors"] == 1
    with np.load(out / "walk_b.npz") as z:
        n = z["joints_root"].shape[0]
    assert summary["frames_written"] == 2 * n  # only the missing shard was written again
    again = preprocess(PreprocessConfig(data=str(sources), format="bvh", out=str(out), workers=1))
    assert again["frames_written"] == 0
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")} == after


def test_two_workers_write_the_same_shards(run1, sources, tmp_path):
    out1, _ = run1
    summary = preprocess(PreprocessConfig(data=str(sources), format="bvh", out=str(tmp_path), workers=2))
    assert _shards(tmp_path) == _shards(out1)
    assert summary["errors"] == 1 and "broken.bvh" in (tmp_path / "errors.txt").read_text()
    # Seeds come from the shard name, not from the worker: the content is the same too.
    with np.load(out1 / "walk_a.npz") as a, np.load(tmp_path / "walk_a.npz") as b:
        assert a.files == b.files
        for k in ("imu_0", "kp_1", "joints_root"):
            np.testing.assert_allclose(a[k], b[k], atol=1e-5, err_msg=k)


def test_twist_reference_reaches_the_bvh_loader(tmp_path):
    from diffcap.io.formats import load_sequences

    src = tmp_path / "take.bvh"
    write_bvh(make_bvh(frames=20, seed=3), src)
    (_, a), = load_sequences(src, "bvh")  # the default: rest (the shipped model's, since session 7)
    (_, b), = load_sequences(src, "bvh", twist_reference="frame0")
    assert a.meta["twist_reference"] == "rest" and b.meta["twist_reference"] == "frame0"
    cfg = PreprocessConfig(data=str(src), format="bvh", out=str(tmp_path / "out"), workers=1,
                           twist_reference="frame0")
    assert preprocess(cfg)["errors"] == 0


def test_mirror_writes_each_sequence_and_its_image(tmp_path):
    src = tmp_path / "take.bvh"
    write_bvh(make_bvh(frames=90, seed=3), src)
    out = tmp_path / "out"
    cfg = PreprocessConfig(data=str(src), format="bvh", out=str(out), workers=1, mirror=True)
    assert preprocess(cfg)["errors"] == 0
    assert _shards(out) == ["take.npz", "take_mirror.npz"]
    with np.load(out / "take.npz") as a, np.load(out / "take_mirror.npz") as b:
        assert json.loads(str(b["meta"]))["name"] == "take_mirror"
        # pelvis-frame joints 1..23 (m): the image's are the counterpart joints' reflected in x
        perm = [k - 1 for k in MIRROR_JOINTS[1:]]
        ja, jb = (z["joints_root"].reshape(len(z["joints_root"]), 23, 3) for z in (a, b))
        np.testing.assert_allclose(jb, ja[:, perm] * [-1, 1, 1], atol=1e-4)


def test_shapes_write_each_sequence_and_its_image_on_generated_bodies(tmp_path):
    """``shapes`` 1 with ``mirror``: four shards, the shape ones on their own (seeded) skeleton,
    the same local rotations; their root-frame joints are those rotations on that skeleton."""
    import torch

    from diffcap.data.features import target_features

    src = tmp_path / "take.bvh"
    write_bvh(make_bvh(frames=90, seed=3), src)
    out = tmp_path / "out"
    cfg = PreprocessConfig(data=str(src), format="bvh", out=str(out), workers=1, mirror=True, shapes=2)
    assert preprocess(cfg)["errors"] == 0
    assert _shards(out) == ["take.npz", "take_mirror.npz", "take_mirror_shape1.npz", "take_mirror_shape2.npz",
                            "take_shape1.npz", "take_shape2.npz"]
    with np.load(out / "take_mirror.npz") as m, np.load(out / "take_mirror_shape1.npz") as ms:
        # the image's own rotations on another body (not the original's)
        np.testing.assert_allclose(ms["gt_local_rot"], m["gt_local_rot"], atol=1e-6)
    with np.load(out / "take_shape1.npz") as b1, np.load(out / "take_shape2.npz") as b2:
        assert not np.allclose(b1["rest_offsets"], b2["rest_offsets"])  # each k its own draw
    with np.load(out / "take.npz") as a, np.load(out / "take_shape1.npz") as b:
        meta = json.loads(str(b["meta"]))
        assert meta["name"] == "take_shape1" and meta["reshaped"]["stature_sd"] == 0.0
        np.testing.assert_allclose(b["gt_local_rot"], a["gt_local_rot"], atol=1e-6)
        la, lb = (np.linalg.norm(z["rest_offsets"], axis=-1) for z in (a, b))
        assert not np.allclose(la[1:22], lb[1:22], rtol=1e-3)  # another body
        joints, _ = target_features(torch.from_numpy(b["gt_local_rot"]).float(),
                                    torch.from_numpy(b["rest_offsets"]).float())
        np.testing.assert_allclose(b["joints_root"], joints.numpy(), atol=1e-4)
        assert not np.allclose(a["joints_root"], b["joints_root"], atol=1e-3)
    again = tmp_path / "again"
    preprocess(PreprocessConfig(data=str(src), format="bvh", out=str(again), workers=1, shapes=1))
    with np.load(out / "take_shape1.npz") as b, np.load(again / "take_shape1.npz") as c:
        np.testing.assert_array_equal(b["rest_offsets"], c["rest_offsets"])  # seeded by the stem and k
    tall = tmp_path / "tall"  # a stature draw on top: every bone of the same body times one factor
    preprocess(PreprocessConfig(data=str(src), format="bvh", out=str(tall), workers=1, shapes=1,
                                shape_stature_sd=0.1))
    with np.load(out / "take_shape1.npz") as b, np.load(tall / "take_shape1.npz") as t:
        f = np.linalg.norm(t["rest_offsets"], axis=-1)[1:] / np.linalg.norm(b["rest_offsets"], axis=-1)[1:]
        np.testing.assert_allclose(f, f[0], rtol=1e-5)
        assert abs(f[0] - 1) > 1e-4
    for bad in ({"shapes": -1}, {"shapes": 1.5}, {"shape_stature_sd": -0.1}, {"shape_stature_sd": True},
                {"shapes": 1, "shape_stature_sd": 0.3}, {"shape_stature_sd": 0.05}):
        with pytest.raises(ValueError, match="shape"):
            PreprocessConfig(data="d", format="bvh", out="o", **bad)
