"""Training windows played backwards in time (``--time-reverse``): a reversed window is what the
reversed motion synthesises to, and runs without the augmentation draw the batches they drew before."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tests.train.test_train import write_walk_shards

from diffcap.data.features import recording_features
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.sensors.camera import place_camera_looking_at
from diffcap.sensors.imu import ImuNoiseModel
from diffcap.train.dataset import ShardDataset
from diffcap.train.loop import DiffCapMethod, TrainConfig
from diffcap.train.translation import TranslationTrainConfig, _windows, clip_targets


def test_a_reversed_clip_synthesises_to_its_features_reversed():
    """Forward walk and the same walk played backwards, noise-free IMUs, one camera: every
    per-frame feature of the one is the other's in reverse order (accelerations included: a
    central second difference does not see the direction of time)."""
    fwd = procedural_walk(2.0, seed=3)
    back = fwd.reversed()
    assert back.name.endswith("_reversed") and back.meta["reversed"]
    cam = place_camera_looking_at(fwd.joints(), torch.Generator().manual_seed(0))
    a = synthesize_recording(fwd, "oracle", seed=1, camera=cam)
    b = synthesize_recording(back, "oracle", seed=1, camera=cam)
    fa, fb = recording_features(a), recording_features(b)
    assert float(np.abs(b.imu_acc).max()) > 5.0  # the walk accelerates (m/s²): not a trivial case
    np.testing.assert_allclose(b.imu_acc, a.imu_acc[::-1], atol=1e-3)  # m/s², world frame
    torch.testing.assert_close(fb.imu, fa.imu.flip(0), atol=1e-4, rtol=0)
    torch.testing.assert_close(fb.joints_root, fa.joints_root.flip(0), atol=1e-5, rtol=0)
    torch.testing.assert_close(fb.rot6d_root, fa.rot6d_root.flip(0), atol=1e-5, rtol=0)
    # keypoints (pixels): each recording draws its own oracle noise, ~0.3 px on the limbs
    err_px = np.linalg.norm(b.kp2d[..., :2] - a.kp2d[::-1, :, :2], axis=-1)
    assert float(np.median(err_px)) < 1.0 and float(err_px.max()) < 8.0


def test_reverse_flips_the_drawn_windows(tmp_path):
    write_walk_shards(tmp_path, range(2), seconds=1.5)
    plain = ShardDataset(tmp_path)
    every = ShardDataset(tmp_path, reverse=1.0)
    half = ShardDataset(tmp_path, reverse=0.5)
    g0, g1, g2 = (torch.Generator().manual_seed(7) for _ in range(3))
    a, b, c = plain.sample(64, g0), every.sample(64, g1), half.sample(64, g2)
    for x, y in ((a.imu, b.imu), (a.kp, b.kp), (a.joints_root, b.joints_root), (a.rot6d_root, b.rot6d_root)):
        torch.testing.assert_close(y, x.flip(1), atol=0, rtol=0)  # the same windows, backwards
    backwards = [bool(torch.equal(c.imu[i], a.imu[i].flip(0))) and not torch.equal(c.imu[i], a.imu[i])
                 for i in range(64)]
    assert 16 < sum(backwards) < 48  # about half
    assert all(backwards[i] or torch.equal(c.imu[i], a.imu[i]) for i in range(64))


def test_no_reverse_draws_what_it_drew_before(tmp_path):
    """reverse 0 takes no extra random draw: a run started before the option resumes exactly."""
    write_walk_shards(tmp_path, range(1), seconds=1.5)
    data = ShardDataset(tmp_path)
    g, ref = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    b = data.sample(8, g)
    k = torch.randint(len(data.starts), (8,), generator=ref)  # the draw sample() made before
    idx = data.starts[k][:, None] + torch.arange(60)[None]
    torch.testing.assert_close(b.imu, data.imu[idx], atol=0, rtol=0)
    assert torch.equal(torch.rand(4, generator=g), torch.rand(4, generator=ref))


def test_reverse_outside_zero_to_one_is_refused(tmp_path):
    write_walk_shards(tmp_path, range(1), seconds=1.5)
    with pytest.raises(ValueError, match="reverse must be in"):
        ShardDataset(tmp_path, reverse=1.5)
    cfg = TrainConfig(shards=str(tmp_path), out=str(tmp_path / "run"), time_reverse=0.25)
    assert DiffCapMethod(cfg).dataset().reverse == 0.25
    with pytest.raises(ValueError, match="time_reverse must be in"):  # refused with the options
        TrainConfig(shards=str(tmp_path), out=str(tmp_path / "run"), time_reverse=1.5)
    from diffcap.errors import InputError
    from diffcap.train.runs import MethodChoice, train_run

    with pytest.raises(InputError, match="applies to --method diffcap only"):  # not silently dropped
        train_run(cfg, MethodChoice("imu-only"))


def test_a_reversed_motion_drops_a_real_imu_recording():
    """A motion with real IMU streams (TotalCapture) plays backwards with virtual IMUs: the real
    ones were not worn through the reversed motion."""
    from dataclasses import replace

    fwd = procedural_walk(1.0, seed=0)
    real = replace(fwd, meta={**fwd.meta, "real_imu": {"ori": np.zeros(3)}})
    back = real.reversed()
    assert "real_imu" not in back.meta and back.meta["reversed"] and "real_imu" in real.meta
    torch.testing.assert_close(back.local_rot, fwd.local_rot.flip(0), atol=0, rtol=0)


def test_a_reversed_walk_moves_the_other_way_for_the_translation_network():
    """The translation network's targets of a walk played backwards: the same inputs in reverse
    order, the pelvis velocity (m/s, pelvis frame) negated one frame over (a backward difference),
    the same feet planted."""
    fwd = procedural_walk(3.0, seed=2, gestures=False)
    noise = ImuNoiseModel.none()
    a, b = clip_targets(fwd, seed=0, imu_noise=noise), clip_targets(fwd.reversed(), seed=0, imu_noise=noise)
    assert float(a.vel_root.norm(dim=-1).mean()) > 0.5  # walking, m/s
    torch.testing.assert_close(b.inputs, a.inputs.flip(0), atol=1e-3, rtol=0)  # float32 second differences
    # world velocities: reversed frame N-1-t is (p[t] - p[t+1]) fps, minus the forward one of frame t+1
    world_a = (a.root_ori @ a.vel_root[..., None])[..., 0]
    world_b = (b.root_ori @ b.vel_root[..., None])[..., 0]
    torch.testing.assert_close(world_b.flip(0)[:-1], -world_a[1:], atol=1e-4, rtol=0)
    assert float((b.contact.flip(0)[:-1] == a.contact[1:]).float().mean()) == 1.0


def test_translation_windows_come_from_the_reversed_clips_at_their_share():
    walks = [procedural_walk(2.0, seed=s) for s in range(2)]
    clips = [clip_targets(w, seed=s, imu_noise=ImuNoiseModel.none()) for s, w in enumerate(walks)]
    back = [clip_targets(w.reversed(), seed=s, imu_noise=ImuNoiseModel.none()) for s, w in enumerate(walks)]
    for i, c in enumerate(back):  # a sentinel per reversed clip: windows told apart exactly
        c.inputs[:] = 100.0 + i
    g = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    plain = _windows(clips, 60, 32, g())
    assert torch.equal(_windows(clips, 60, 32, g(), back, 0.0)["inputs"], plain["inputs"])  # no extra draw
    every = _windows(clips, 60, 32, g(), back, 1.0)["inputs"]
    assert bool((every >= 100.0).all())  # every window from a reversed clip, whole
    clip_of = (every[:, 0, 0] - 100.0).long()
    assert set(clip_of.tolist()) == {0, 1} and bool((every == every[:, :1, :1]).all())
    half = _windows(clips, 60, 200, g(), back, 0.5)["inputs"]
    from_back = (half >= 100.0).all(dim=(1, 2))
    assert bool((from_back | (half < 100.0).all(dim=(1, 2))).all())  # no window mixes the two
    assert 0.35 < float(from_back.float().mean()) < 0.65
    with pytest.raises(ValueError, match="time_reverse must be in"):
        TranslationTrainConfig(out="x", time_reverse=-0.1)
