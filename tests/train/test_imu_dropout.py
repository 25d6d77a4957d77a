"""Training windows with one limb sensor missing (``--imu-dropout``): the sensor's features are
what an invalid sensor gives at capture time, the rest of the window is untouched."""

from __future__ import annotations

import pytest
import torch
from tests.train.test_train import write_walk_shards

from diffcap.sensors.normalize import normalize_imu
from diffcap.train.dataset import ShardDataset
from diffcap.train.loop import TrainConfig


def test_a_dropped_sensor_reads_as_an_invalid_one(tmp_path):
    write_walk_shards(tmp_path, range(2), seconds=1.5)
    plain, every = ShardDataset(tmp_path), ShardDataset(tmp_path, imu_dropout=1.0)
    a = plain.sample(64, torch.Generator().manual_seed(7))
    b = every.sample(64, torch.Generator().manual_seed(7))
    for x, y in ((a.kp, b.kp), (a.joints_root, b.joints_root), (a.rot6d_root, b.rot6d_root)):
        assert torch.equal(x, y)  # the same windows; only the IMU features differ
    # An invalid sensor at capture time: its 9 orientation and 3 acceleration features zero.
    ori = torch.eye(3).expand(2, 6, 3, 3).clone()
    ori[:, 2] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    acc = torch.ones(2, 6, 3)
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[:, 2] = False
    invalid = normalize_imu(ori, acc, valid)[0] == 0
    changed = (a.imu != b.imu).any(1)  # (windows, 72): features that differ anywhere in a window
    sensors = set()
    for i in range(64):
        gone = (b.imu[i] == 0).all(0) & (a.imu[i] != 0).any(0)
        assert changed[i].sum() > 0 and torch.equal(changed[i], gone & changed[i])  # only zeroed
        blocks = [s for s in range(5) if gone[9 * s : 9 * s + 9].all() and gone[54 + 3 * s : 57 + 3 * s].all()
                  ]
        assert len(blocks) == 1, blocks  # exactly one sensor, both of its blocks
        sensors.add(blocks[0])
    assert sensors == set(range(5))  # any of the five; never the pelvis
    s = 2  # the invalid sensor above: the same features are the zero ones
    mask = torch.zeros(72, dtype=torch.bool)
    mask[9 * s : 9 * s + 9] = True
    mask[54 + 3 * s : 57 + 3 * s] = True
    assert torch.equal(invalid & mask, mask)
    half = ShardDataset(tmp_path, imu_dropout=0.5).sample(64, torch.Generator().manual_seed(7))
    dropped = [not torch.equal(half.imu[i], a.imu[i]) for i in range(64)]
    assert 16 < sum(dropped) < 48
    with pytest.raises(ValueError, match="imu_dropout"):
        TrainConfig(shards=str(tmp_path), out=str(tmp_path / "o"), imu_dropout=1.5)
