"""The learned root translation: frames and units of the network's inputs and targets on known
cases, training that lowers the loss, causal chunked running, and checkpoint errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from diffcap.body.motion import MotionSequence
from diffcap.body.skeleton import Skeleton
from diffcap.data.procedural import procedural_walk
from diffcap.errors import InputError
from diffcap.geometry import axis_rotation
from diffcap.inference.translation import RootTracker, tracker_imu
from diffcap.models.translation_net import (
    TranslationNet,
    TranslationNetConfig,
    load_translation_net,
    save_translation_net,
    translation_inputs,
)
from diffcap.sensors.imu import ImuNoiseModel
from diffcap.train.translation import TranslationTrainConfig, clip_targets, train_translation


def _random_rot(gen, n):
    yaw, tilt = torch.rand(n, generator=gen) * 6, torch.rand(n, generator=gen)
    return axis_rotation("Y", yaw) @ axis_rotation("X", tilt)


def test_inputs_are_root_frame_and_heading_invariant():
    gen = torch.Generator().manual_seed(0)
    ori = torch.stack([_random_rot(gen, 4) for _ in range(6)], 1)  # (4, 6, 3, 3) world
    acc = torch.randn(4, 6, 3, generator=gen)  # world m/s²
    rel = torch.randn(4, 24, 3, generator=gen) * 0.3
    rel[:, 0] = 0
    valid = torch.ones(4, 6, dtype=torch.bool)
    x = translation_inputs(ori, acc, valid, rel)
    # Turning the whole scene about world up (the heading) changes nothing.
    yaw = axis_rotation("Y", torch.tensor(1.1))
    x_turned = translation_inputs(yaw @ ori, acc @ yaw.T, valid, rel @ yaw.T)
    assert torch.allclose(x, x_turned, atol=1e-5)
    # Known values: the pelvis acceleration in the root frame and the up axis in the root frame.
    R = ori[:, 5]
    pelvis_acc_root = (R.transpose(-1, -2) @ acc[:, 5, :, None])[..., 0]
    assert torch.allclose(x[:, 45 + 15 : 45 + 18], pelvis_acc_root, atol=1e-5)
    assert torch.allclose(x[:, 63:66], R[:, 1, :], atol=1e-6)  # R^T e_y = second row of R
    # A tilt is not invariant: gravity's direction in the root frame is read.
    tilt = axis_rotation("X", torch.tensor(0.5))
    assert not torch.allclose(x, translation_inputs(tilt @ ori, acc @ tilt.T, valid, rel @ tilt.T), atol=1e-3)


def test_dropped_sensor_inputs_are_zero():
    ori = torch.eye(3).expand(2, 6, 3, 3).clone()
    ori[0, 1] = float("nan")
    acc = torch.ones(2, 6, 3)
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[0, 1] = False
    x = translation_inputs(ori, acc, valid, torch.zeros(2, 24, 3))
    assert torch.isfinite(x).all()
    assert torch.all(x[0, 9:18] == 0) and torch.all(x[0, 45 + 3 : 45 + 6] == 0)
    assert torch.all(x[1, 9:18] == torch.eye(3).flatten())


def _sliding_stand(seconds=2.0, speed=(0.5, 0.0, 0.0), yaw=math.pi / 2):
    """A rest pose yawed by ``yaw`` whose pelvis moves at ``speed`` (world, m/s)."""
    n = int(seconds * 60)
    local = torch.eye(3).expand(n, 24, 3, 3).clone()
    local[:, 0] = axis_rotation("Y", torch.tensor(yaw))
    t = torch.arange(n)[:, None] / 60.0
    trans = torch.tensor([0.0, 0.95, 0.0]) + t * torch.tensor(speed)
    return MotionSequence(local, trans, Skeleton.smpl_neutral(), 60.0, name="slide")


def test_targets_velocity_in_pelvis_frame_and_contact():
    noise = ImuNoiseModel.none()
    moving = clip_targets(_sliding_stand(), seed=0, imu_noise=noise)
    # World +X at 0.5 m/s seen from a pelvis yawed +90° about Y: root frame = R^T v.
    R = moving.root_ori[10].double()
    expect = R.T @ torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64)
    assert torch.allclose(moving.vel_root[10].double(), expect, atol=1e-3)
    assert torch.allclose(expect, torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64), atol=1e-6)
    # The feet move with the body at 0.5 m/s = 8.3 mm/frame > 8 mm: not in contact.
    assert float(moving.contact.mean()) == 0.0
    still = clip_targets(_sliding_stand(speed=(0.0, 0.0, 0.0)), seed=0, imu_noise=noise)
    assert float(still.contact.mean()) == 1.0 and float(still.vel_root.abs().max()) < 1e-4


def test_training_lowers_the_loss_and_writes_a_loadable_checkpoint(tmp_path):
    seqs = [(f"walk{s}", procedural_walk(seconds=8.0, seed=s)) for s in range(6)]
    cfg = TranslationTrainConfig(out=str(tmp_path / "tr"), steps=120, batch=8, window=90, lr=3e-3,
                                 hidden=32, layers=1, threads=1)
    res = train_translation(cfg, seqs, progress=False)
    log = [json.loads(line) for line in (tmp_path / "tr.loss.jsonl").read_text().splitlines()]
    assert res["clips"] == 6 and len(log) >= 3
    assert log[-1]["loss"] < 0.6 * log[0]["loss"]
    net = load_translation_net(tmp_path / "tr")
    assert net.config.hidden == 32 and not net.training


def _rel_and_imu(seconds=3.0, seed=1):
    seq = procedural_walk(seconds=seconds, seed=seed)
    from diffcap.sensors.imu import synthesize_imu

    glob, joints = seq.fk()
    ori, acc = synthesize_imu(glob, joints, seq.fps)
    valid = np.ones((len(seq), 6), dtype=bool)
    return joints - joints[:, :1], tracker_imu(ori.numpy(), acc.numpy(), valid, ori[:, 5].numpy())


def test_learned_tracker_in_chunks_equals_one_pass():
    torch.manual_seed(0)
    net = TranslationNet(TranslationNetConfig(hidden=16, layers=1)).eval()
    rel, imu = _rel_and_imu()
    a = RootTracker(use_camera=False, net=net).run(rel, imu=imu)
    tr = RootTracker(use_camera=False, net=net)
    cuts = [0, 37, 38, 101, len(rel)]
    b = torch.cat([tr.run(rel[s:e], imu=tuple(x[s:e] for x in imu))
                   for s, e in zip(cuts, cuts[1:], strict=False)])
    assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="imu"):
        RootTracker(use_camera=False, net=net).run(rel)


def test_translation_checkpoint_errors(tmp_path):
    net = TranslationNet(TranslationNetConfig(hidden=8, layers=1))
    path = save_translation_net(net, tmp_path / "t")
    assert torch.equal(load_translation_net(path).in_std, net.in_std)
    cfg = json.loads((path / "config.json").read_text())
    cfg["method"] = "diffcap"
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(InputError, match="not a translation model"):
        load_translation_net(path)
    cfg["method"] = "translation"
    cfg["model"]["hidden"] = 9
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(InputError, match="do not match"):
        load_translation_net(path)
    (path / "model.safetensors").write_bytes(b"junk")
    with pytest.raises(InputError, match="unreadable"):
        load_translation_net(path)


def test_shipped_network_follows_a_planted_walk_from_noisy_imus():
    """The shipped network (trained on mocap) on a generated walk whose root keeps the standing
    foot planted, IMUs synthesised with the noise model, no camera: it walks the truth's way
    (the displacement's direction within 10 degrees: a network that also learnt backward walking
    must not turn a forward walk round) and the root's mean error stays under 60 % of a still
    root's. Measured: 43 % for the network of session 24 (width 256, half its training windows
    played backwards; 36-48 % over noise seeds 0-2, all overshooting the 2.2 m walked by 1.2-1.4
    m), 25 % for the network of sessions 7-23 (25-29 %), 9 % for the network of sessions 1-6, 8 %
    for the foot-height rule alone. Each newer network was better on every real held-out set
    (docs/translation.md) and worse on this generated walk."""
    from planted import planted_walk

    from diffcap.inference.translation import load_translation

    seq, joints, _ = planted_walk(6.0)
    glob, j = MotionSequence(seq.local_rot, joints[:, 0], seq.skeleton, seq.fps).fk()
    from diffcap.sensors.imu import synthesize_imu

    ori, acc = synthesize_imu(glob, j, 60.0)
    ori, acc, valid = ImuNoiseModel().apply(ori, acc, 60.0, torch.Generator().manual_seed(0))
    ori = torch.nan_to_num(ori)
    imu = tracker_imu(ori.numpy(), acc.numpy(), valid.numpy(), ori[:, 5].numpy())
    trans = RootTracker(use_camera=False, net=load_translation("learned")).run(j - j[:, :1], imu=imu)
    gt = j[:, 0]
    err = ((trans - trans[:1]) - (gt - gt[:1]))[:, [0, 2]].norm(dim=-1).mean()
    still = (gt - gt[:1])[:, [0, 2]].norm(dim=-1).mean()
    walked, est = (gt[-1] - gt[0])[[0, 2]], (trans[-1] - trans[0])[[0, 2]]
    assert float(torch.dot(walked, est) / (walked.norm() * est.norm())) > math.cos(math.radians(10))
    assert float(still) > 1.0 and float(err) < 0.60 * float(still)


def test_pelvis_dropout_with_garbage_values_keeps_the_track_finite():
    torch.manual_seed(0)
    net = TranslationNet(TranslationNetConfig(hidden=16, layers=1)).eval()
    rel, (ori, acc, valid) = _rel_and_imu(seconds=2.0)
    acc, valid = acc.copy(), valid.copy()
    acc[50:60, 5] = np.inf  # a dropped pelvis sensor whose reading is garbage
    valid[50:60, 5] = False
    imu = tracker_imu(ori, acc, valid, ori[:, 5])
    trans = RootTracker(use_camera=False, net=net).run(rel, imu=imu)
    assert torch.isfinite(trans).all()


def test_capture_uses_the_translation_network_it_is_given(tmp_path, model):
    """``CaptureConfig.translation_checkpoint`` (``--translation-checkpoint``): offline and live
    capture move the root with that network, the shipped folder named gives the default, the
    pose does not change, and the setting is recorded."""
    from diffcap.data.synthesize import synthesize_recording
    from diffcap.inference.pipeline import CaptureConfig, Pipeline
    from diffcap.models.shipped import shipped_translation_checkpoint

    torch.manual_seed(0)
    save_translation_net(TranslationNet(TranslationNetConfig(hidden=8, layers=1)), tmp_path / "tr")
    rec = synthesize_recording(procedural_walk(seconds=2.0, seed=0), "clean", seed=0)
    mine = CaptureConfig(stride=30, translation_checkpoint=str(tmp_path / "tr"))
    shipped = Pipeline(model, CaptureConfig(stride=30)).capture(rec)
    named = Pipeline(model, CaptureConfig(stride=30,
                                          translation_checkpoint=str(shipped_translation_checkpoint())))
    other = Pipeline(model, mine)
    a = other.capture(rec)
    assert torch.equal(named.capture(rec).trans, shipped.trans)
    assert float((a.trans - shipped.trans).norm(dim=-1).max()) > 0.01  # metres: another network moved it
    assert torch.equal(a.local_rot, shipped.local_rot)
    assert other.applied()["translation_checkpoint"] == str(tmp_path / "tr")
    eng = Pipeline(model, CaptureConfig(mode="stream", stride=10, translation_checkpoint=str(tmp_path / "tr"))
                   ).stream(rec.K, rec.cam_R, rec.cam_t, rec.fps)
    assert eng.tracker.net.config.hidden == 8
    with pytest.raises(InputError, match="not a checkpoint directory"):  # refused before any capture
        Pipeline(model, CaptureConfig(translation_checkpoint=str(tmp_path / "none")))
    from diffcap.live.server import LiveServer, ServerConfig

    with pytest.raises(InputError, match="not a checkpoint directory"):  # the server, before it listens
        LiveServer(model, ServerConfig(capture=CaptureConfig(mode="stream", stride=10,
                                                             translation_checkpoint=str(tmp_path / "none"))))
    with pytest.raises(ValueError, match="needs translation 'learned'"):
        CaptureConfig(translation="heuristic", translation_checkpoint=str(tmp_path / "tr"))


def test_a_network_retrained_into_the_same_folder_is_loaded_again(tmp_path):
    """load_translation keeps a network per folder for the process, but not past a rewrite of
    its weights (a user retraining into the same --out and capturing again)."""
    import os

    from diffcap.inference.translation import load_translation

    torch.manual_seed(0)
    save_translation_net(TranslationNet(TranslationNetConfig(hidden=8, layers=1)), tmp_path / "t")
    first = load_translation("learned", str(tmp_path / "t"))
    assert load_translation("learned", str(tmp_path / "t")) is first  # cached
    torch.manual_seed(1)
    save_translation_net(TranslationNet(TranslationNetConfig(hidden=8, layers=1)), tmp_path / "t",
                         overwrite=True)
    weights = tmp_path / "t" / "model.safetensors"
    st = weights.stat()
    os.utime(weights, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # a later write, whatever the clock
    again = load_translation("learned", str(tmp_path / "t"))
    assert again is not first
    w0, w1 = (dict(n.named_parameters())["lstm.weight_ih_l0"] for n in (first, again))
    assert not torch.equal(w0, w1)
