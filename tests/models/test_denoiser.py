import pytest
import torch

from diffcap.models import PRESETS, JointDiffusionModel, PoseDiffusionModel


def _inputs(batch=3, time=60, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "x_joints": torch.randn(batch, time, 69, generator=g),
        "x_rot": torch.randn(batch, time, 144, generator=g),
        "t": torch.randint(0, 1000, (batch,), generator=g),
        "imu": torch.randn(batch, time, 72, generator=g),
        "kp": torch.randn(batch, time, 33, 3, generator=g),
    }


@pytest.mark.parametrize("time", [60, 17])
def test_forward_shapes_tiny(time):
    torch.manual_seed(0)
    jdm, pdm = (
        JointDiffusionModel(PRESETS["tiny"]).eval(),
        PoseDiffusionModel(PRESETS["tiny"]).eval(),
    )
    x = _inputs(time=time)
    p0 = jdm(x["x_joints"], x["t"], x["imu"], x["kp"], torch.tensor([True, False, True]))
    assert p0.shape == (3, time, 69)
    r0 = pdm(x["x_rot"], x["t"], p0, x["imu"])
    assert r0.shape == (3, time, 144)
    assert torch.isfinite(p0).all() and torch.isfinite(r0).all()


def test_dropped_condition_makes_jdm_independent_of_keypoints():
    torch.manual_seed(0)
    jdm = JointDiffusionModel(PRESETS["tiny"]).eval()
    a, b = _inputs(seed=1), _inputs(seed=2)
    drop = torch.zeros(3, dtype=torch.bool)
    out_a = jdm(a["x_joints"], a["t"], a["imu"], a["kp"], drop)
    out_b = jdm(a["x_joints"], a["t"], a["imu"], b["kp"], drop)
    torch.testing.assert_close(out_a, out_b, rtol=0, atol=0)
    keep = torch.ones(3, dtype=torch.bool)
    assert not torch.allclose(
        jdm(a["x_joints"], a["t"], a["imu"], a["kp"], keep),
        jdm(a["x_joints"], a["t"], a["imu"], b["kp"], keep),
    )


def test_jdm_and_pdm_depend_on_the_noise_level():
    torch.manual_seed(0)
    jdm, pdm = (
        JointDiffusionModel(PRESETS["tiny"]).eval(),
        PoseDiffusionModel(PRESETS["tiny"]).eval(),
    )
    x = _inputs()
    t2 = (x["t"] + 300) % 1000
    assert not torch.allclose(
        jdm(x["x_joints"], x["t"], x["imu"], x["kp"]), jdm(x["x_joints"], t2, x["imu"], x["kp"])
    )
    assert not torch.allclose(
        pdm(x["x_rot"], x["t"], x["x_joints"], x["imu"]),
        pdm(x["x_rot"], t2, x["x_joints"], x["imu"]),
    )


def test_short_window_keypoints_are_zero_padded():
    torch.manual_seed(0)
    jdm = JointDiffusionModel(PRESETS["tiny"]).eval()
    kp = torch.randn(2, 20, 33, 3)
    padded = torch.cat([kp, torch.zeros(2, 40, 33, 3)], dim=1)
    torch.testing.assert_close(jdm.encode_keypoints(kp), jdm.encode_keypoints(padded))


def test_bad_shapes_are_rejected():
    jdm, pdm = JointDiffusionModel(PRESETS["tiny"]), PoseDiffusionModel(PRESETS["tiny"])
    x = _inputs(time=61)
    with pytest.raises(ValueError, match="kp"):
        jdm(x["x_joints"], x["t"], x["imu"], x["kp"])
    with pytest.raises(ValueError, match="window"):
        pdm(x["x_rot"], x["t"], x["x_joints"], x["imu"])
    x = _inputs()
    with pytest.raises(ValueError, match="imu"):
        jdm(x["x_joints"], x["t"], x["imu"][:, :, :54], x["kp"])
