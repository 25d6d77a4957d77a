"""``diffcap capture --view`` / ``--view-file``: the Rerun recording (entity paths, frame counts,
the world's up axis, the camera) read back from the .rrd, and the error without the extra."""

from __future__ import annotations

import importlib.util
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from diffcap.cli import main
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.errors import InputError
from diffcap.indices import IMU_NAMES
from diffcap.io import view

PER_FRAME = ["/world/capture/bones", "/world/capture/joints", "/world/truth/bones", "/world/truth/joints",
             "/world/camera/keypoints", "/metrics/joint_error_mm"] + [f"/world/imu/{s}" for s in IMU_NAMES]
STATIC = ["/world", "/world/camera", "/world/capture/root_path", "/world/truth/root_path", "/settings"]


def _rerun():
    rr = pytest.importorskip("rerun", reason="the view extra is not installed (pip install 'diffcap[view]')")
    return rr


@pytest.fixture
def rec():
    return synthesize_recording(procedural_walk(1.0, seed=1), "clean", seed=2)


def _read(rr, path: Path) -> tuple[dict, dict]:
    """(entity -> frames it has rows on, entity -> {column: value of its static row}); frames
    also under (entity, archetype), e.g. ("/world/imu/head", "Arrows3D")."""
    reader = getattr(getattr(rr, "chunk", None), "RrdReader", None)
    if reader is None:
        pytest.skip(f"rerun-sdk {rr.__version__} has no RrdReader to read the file back")
    frames: dict[str, set[int]] = defaultdict(set)
    static: dict[str, dict] = defaultdict(dict)
    for ch in reader(path).stream().to_chunks():
        rb = ch.to_record_batch()
        if ch.is_static:
            for c in (c for c in rb.schema.names if ":" in c):
                v = rb.column(c)[0].as_py()  # the row's instances
                static[ch.entity_path][c] = v[0] if isinstance(v, list) and len(v) == 1 else v
        elif "frame" in rb.schema.names:
            seen = set(rb.column("frame").to_pylist())
            frames[ch.entity_path] |= seen
            for archetype in {c.split(":")[0] for c in rb.schema.names if ":" in c}:
                frames[ch.entity_path, archetype] |= seen
    return frames, static


def test_a_saved_view_reads_back_with_every_entity_per_frame(rec, tmp_path):
    rr = _rerun()
    rec.imu_valid[10:20, 0] = False  # a left-forearm dropout: its axes are cleared there
    truth = view.truth_joints(rec)
    cap = SimpleNamespace(joints=torch.from_numpy(truth + 0.01), fps=rec.fps)
    out = view.show_capture(cap, rec, save=tmp_path / "v" / "take.rrd", meta={"method": "test"}, name="take")
    assert out.is_file() and out.stat().st_size > 10_000
    frames, static = _read(rr, out)
    n = rec.num_frames
    for entity in PER_FRAME:
        assert frames[entity] == set(range(n)), entity
    dropout = set(range(10, 20))
    assert frames["/world/imu/left_forearm", "Clear"] == dropout
    assert frames["/world/imu/left_forearm", "Arrows3D"] == set(range(n)) - dropout
    assert frames["/world/imu/right_forearm", "Arrows3D"] == set(range(n))
    for entity in STATIC:
        assert entity in static, entity
    assert static["/world"]["ViewCoordinates:xyz"] == [3, 1, 6]  # right, up, back: Y up, right-handed
    cam = static["/world/camera"]
    assert cam["Pinhole:camera_xyz"] == [3, 2, 5]  # OpenCV: right, down, forward
    # Stored column-major: the camera's K and world -> camera rotation as the Recording has them.
    np.testing.assert_allclose(np.reshape(cam["Pinhole:image_from_camera"], (3, 3)).T, rec.K, rtol=1e-6)
    np.testing.assert_allclose(np.reshape(cam["Transform3D:mat3x3"], (3, 3)).T, rec.cam_R, atol=1e-6)
    np.testing.assert_allclose(cam["Transform3D:translation"], rec.cam_t, atol=1e-6)
    # ChildFromParent: X_cam = cam_R X_world + cam_t
    assert cam["Transform3D:relation"] == rr.TransformRelation.ChildFromParent.value


def test_sensor_axes_are_the_recordings_orientations_on_the_bones(rec):
    truth = view.truth_joints(rec)
    pos = view.sensor_positions(truth)
    assert pos.shape == (rec.num_frames, 6, 3)
    np.testing.assert_allclose(pos[:, 5], truth[:, 0])  # the pelvis sensor at the pelvis
    np.testing.assert_allclose(pos[:, 0], 0.5 * (truth[:, 18] + truth[:, 20]))  # mid forearm


def test_capture_cli_saves_a_view_without_a_display(rec, tmp_path, monkeypatch, capsys):
    rr = _rerun()
    from diffcap.models.checkpoint import save_checkpoint
    from diffcap.models.config import ModelConfig
    from diffcap.models.two_stage import TwoStageModel

    torch.manual_seed(0)
    ckpt = save_checkpoint(TwoStageModel(ModelConfig.from_preset("tiny")), tmp_path / "tiny")
    short = synthesize_recording(procedural_walk(1.5, seed=3), "clean", seed=4)
    path = short.save(tmp_path / "take.npz")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(view.sys, "platform", "linux")
    out = tmp_path / "take_capture.npz"
    assert main(["capture", "--checkpoint", str(ckpt), "--inputs", str(path), "--out", str(out),
                 "--view", "rerun"]) == 0
    saved = out.with_suffix(".rrd")
    assert "no display" in capsys.readouterr().out and saved.is_file()
    frames, static = _read(rr, saved)
    assert frames["/world/capture/joints"] == set(range(short.num_frames))
    assert '"method": "diffcap"' in static["/settings"]["TextDocument:text"]


def test_without_the_extra_the_error_says_what_to_install(tmp_path, monkeypatch, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "rerun" else real(name, *a))
    with pytest.raises(InputError, match=r"pip install 'diffcap\[view\]'"):
        view.check_available()
    # The command refuses before it reads anything or loads a model.
    rc = main(["capture", "--inputs", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "c.npz"),
               "--view-file", str(tmp_path / "v.rrd")])
    err = capsys.readouterr().err
    assert rc == 2 and "diffcap[view]" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_a_view_file_must_be_an_rrd(tmp_path, capsys):
    _rerun()
    rc = main(["capture", "--inputs", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "c.npz"),
               "--view-file", str(tmp_path / "v.mp4")])
    assert rc == 2 and ".rrd" in capsys.readouterr().err
