import numpy as np
import pytest
import torch

from diffcap.errors import InputError
from diffcap.intake.imu_import import import_imu, recording_from_imu


def streams(n=30):
    rng = np.random.default_rng(0)
    ori = np.tile(np.eye(3, dtype=np.float32), (n, 6, 1, 1))
    acc = rng.normal(0, 0.3, (n, 6, 3)).astype(np.float32)
    return ori, acc


def test_g_is_converted_to_metres_per_second_squared():
    ori, acc = streams()
    rec = recording_from_imu(ori, acc / 9.81, acc_unit="g")
    assert np.allclose(rec.imu_acc, acc, atol=1e-5)
    assert rec.kp2d[..., 2].max() == 0  # no camera


def test_gravity_left_in_is_refused():
    ori, acc = streams()
    acc[..., 1] += 9.81
    with pytest.raises(InputError, match="gravity"):
        recording_from_imu(ori, acc)


def test_nan_samples_become_dropouts(tmp_path):
    ori, acc = streams()
    acc[5, 2] = np.nan
    torch.save(torch.from_numpy(ori), tmp_path / "ori.pt")
    torch.save(torch.from_numpy(acc), tmp_path / "acc.pt")
    rec = import_imu(tmp_path / "ori.pt", tmp_path / "acc.pt")
    assert not rec.imu_valid[5, 2] and rec.imu_valid.sum() == 30 * 6 - 1
    rec.save(tmp_path / "rec.npz")


def test_bad_shapes_and_files_name_the_problem(tmp_path):
    ori, acc = streams()
    with pytest.raises(InputError, match="expected ori"):
        recording_from_imu(ori[:, :5], acc[:, :5])
    (tmp_path / "bad.pt").write_bytes(b"not a tensor")
    with pytest.raises(InputError, match="bad.pt"):
        import_imu(tmp_path / "bad.pt", tmp_path / "bad.pt")
