"""The forearms and shins where their IMUs say (CaptureConfig.imu_lock, offline.sensed_bones_from_imus)."""

import pytest
import torch
from tests.inference.streamed import streamed_and_offline

from diffcap.body.skeleton import forward_kinematics, local_to_global
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.geometry import axis_angle_to_matrix, geodesic_angle
from diffcap.indices import IMU_JOINTS
from diffcap.inference.offline import sensed_bones_from_imus
from diffcap.inference.pipeline import CaptureConfig, Pipeline

SENSED = IMU_JOINTS[:4]  # left / right forearm (elbow joints), left / right shin (knee joints)


def turns(shape, seed, scale=0.6):
    g = torch.Generator().manual_seed(seed)
    return axis_angle_to_matrix(torch.randn(*shape, 3, generator=g, dtype=torch.float64) * scale)


def test_the_sensed_bones_take_their_sensors_world_orientation_and_nothing_else_moves():
    n = 30
    glob_root, root_ori, imu = turns((n, 24), 1), turns((n,), 2), turns((n, 6), 3)
    valid = torch.ones(n, 6, dtype=torch.bool)
    valid[5:9, 2] = False  # the left shin's sensor drops out for four frames
    imu[12, 1] = float("nan")  # and the right forearm's reports NaN once
    out = sensed_bones_from_imus(glob_root, root_ori, imu, valid)
    world = root_ori[:, None] @ out[:, :1].transpose(-1, -2) @ out  # as assemble builds it
    for s, j in enumerate(SENSED):
        ok = valid[:, s] & torch.isfinite(imu[:, s]).flatten(-2).all(-1)
        torch.testing.assert_close(world[ok, j], imu[ok, s], atol=1e-12, rtol=0)
        torch.testing.assert_close(out[~ok, j], glob_root[~ok, j], atol=0, rtol=0)  # kept where unsure
    others = [j for j in range(24) if j not in SENSED]
    torch.testing.assert_close(out[:, others], glob_root[:, others], atol=0, rtol=0)  # hands, feet, head too
    assert torch.isfinite(out).all()
    assert int((~torch.isclose(out, glob_root).flatten(-2).all(-1)).sum()) == 4 * n - 4 - 1


def test_a_capture_puts_forearms_and_shins_on_their_imus_unless_asked_not_to(model):
    rec = synthesize_recording(procedural_walk(seconds=2.0, seed=1), "clean", seed=2)
    plain = {"body": "recording", "refine": False, "smooth": 0, "hinges": False}
    on = Pipeline(model, CaptureConfig(**plain))  # imu_lock: on by default
    off = Pipeline(model, CaptureConfig(**plain, imu_lock=False))
    locked, free = on.capture(rec), off.capture(rec)
    # the elbows held to their hinges (on by default) keep the forearms where the lock put them
    hinged = Pipeline(model, CaptureConfig(body="recording", refine=False, smooth=0)).capture(rec)
    torch.testing.assert_close(local_to_global(hinged.local_rot)[:, list(SENSED)],
                               local_to_global(locked.local_rot)[:, list(SENSED)], atol=1e-5, rtol=0)
    assert on.applied()["imu_lock"] is True and off.applied()["imu_lock"] is False
    imu = torch.from_numpy(rec.imu_ori).double()
    torch.testing.assert_close(local_to_global(locked.local_rot.double())[:, list(SENSED)], imu[:, :4],
                               atol=1e-5, rtol=0)  # float32 chains
    err = torch.rad2deg(geodesic_angle(local_to_global(free.local_rot.double())[:, list(SENSED)], imu[:, :4]))
    assert err.mean() > 5  # an untrained network is far off
    for cap in (locked, free):
        _, joints = forward_kinematics(cap.local_rot, cap.offsets)
        torch.testing.assert_close(cap.joints, joints + cap.trans[:, None], atol=1e-5, rtol=0)
    # the parents of the sensed bones (upper arms, thighs) and the root are the network's own
    for j in (0, 16, 17, 1, 2):
        torch.testing.assert_close(local_to_global(locked.local_rot)[:, j],
                                   local_to_global(free.local_rot)[:, j], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="imu_lock must be True or False"):
        CaptureConfig(imu_lock=1)


@pytest.mark.parametrize("smooth", [0, 2])
def test_a_stream_locks_as_offline_capture_does(model, smooth):
    rec = synthesize_recording(procedural_walk(seconds=157 / 60, seed=1), "occluded", seed=2)
    # imu_lock on: the default; without the hinges, so that the lock alone is what is compared
    streamed, joints, offline = streamed_and_offline(model, rec, body="recording", stride=10, smooth=smooth,
                                                     hinges=False)
    torch.testing.assert_close(streamed, offline.local_rot, atol=1e-4, rtol=0)
    torch.testing.assert_close(joints, offline.joints, atol=1e-4, rtol=0)


def test_baselines_are_not_locked():
    """The comparison methods are the networks' output: imu_lock and hinges are DiffCap's."""
    from diffcap.models.baselines.config import BaselineConfig
    from diffcap.models.baselines.networks import build_baseline

    torch.manual_seed(0)
    baseline = build_baseline(BaselineConfig.from_preset("imu-only", "tiny")).eval()
    rec = synthesize_recording(procedural_walk(seconds=2.0, seed=1), "clean", seed=2)
    on, off = (Pipeline(baseline, CaptureConfig(method="imu-only", body="recording", imu_lock=lock))
               for lock in (True, False))
    assert on.applied()["imu_lock"] is False and on.applied()["hinges"] is False
    torch.testing.assert_close(on.capture(rec).local_rot, off.capture(rec).local_rot, atol=0, rtol=0)
