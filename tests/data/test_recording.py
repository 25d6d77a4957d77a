"""The Recording (docs/recording-format.md): lossless round trip, atomic save, one clear error
per bad input."""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from diffcap.data.procedural import procedural_walk
from diffcap.data.recording import Recording
from diffcap.data.synthesize import synthesize_recording
from diffcap.errors import InputError


@pytest.fixture(scope="module")
def rec() -> Recording:
    return synthesize_recording(procedural_walk(1.0, seed=3), "occluded", seed=5)


def _raw(rec: Recording, tmp_path: Path) -> dict[str, np.ndarray]:
    """The arrays of a correctly saved file, to corrupt one at a time."""
    path = rec.save(tmp_path / "good.npz")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _write(tmp_path: Path, arrays: dict[str, np.ndarray], name: str = "bad.npz") -> Path:
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


def _load_error(path: Path) -> str:
    with pytest.raises(InputError) as e:
        Recording.load(path)
    msg = str(e.value)
    assert str(path) in msg, msg
    return msg


def test_save_load_round_trip_keeps_every_key(rec, tmp_path):
    assert rec.has_ground_truth and rec.rest_offsets is not None and rec.joint_valid is not None
    back = Recording.load(rec.save(tmp_path / "sub" / "r.npz"))
    for f in fields(Recording):
        a, b = getattr(rec, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert b.shape == a.shape, f.name
            np.testing.assert_array_equal(b, a, err_msg=f.name)
        else:
            assert a == b, f.name
    assert back.meta["condition"] == "occluded" and back.meta["seed"] == 5
    with np.load(tmp_path / "sub" / "r.npz") as z:
        assert str(z["format"]) == "diffcap-recording" and int(z["version"]) == 1
        assert z["imu_ori"].dtype == np.float32 and z["imu_valid"].dtype == np.bool_


def test_round_trip_keeps_nan_of_dropped_sensors(rec, tmp_path):
    valid = rec.imu_valid.copy()
    valid[3:7, 2] = False
    acc = rec.imu_acc.copy()
    acc[3:7, 2] = np.nan
    ori = rec.imu_ori.copy()
    ori[3:7, 2] = np.nan
    back = Recording.load(replace(rec, imu_valid=valid, imu_acc=acc, imu_ori=ori).save(tmp_path / "r.npz"))
    assert np.isnan(back.imu_acc[3:7, 2]).all() and np.isnan(back.imu_ori[3:7, 2]).all()
    np.testing.assert_array_equal(back.imu_valid, valid)


def test_failed_validation_writes_nothing_and_keeps_the_old_file(rec, tmp_path):
    path = tmp_path / "r.npz"
    bad_kp = rec.kp2d.copy()
    bad_kp[0, 0, 2] = 2.0
    bad = replace(rec, kp2d=bad_kp)
    with pytest.raises(InputError, match="kp2d"):
        bad.save(path)
    assert list(tmp_path.iterdir()) == []
    rec.save(path)
    before = path.read_bytes()
    with pytest.raises(InputError, match="kp2d"):
        bad.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npz"]  # no temp file left behind
    Recording.load(path)


def _corrupt(key: str, fn):
    def apply(a: dict[str, np.ndarray]) -> None:
        a[key] = fn(a[key].copy(), a)

    return apply


def _nan_where_valid(x, a):
    x[4, 1, 0] = np.nan
    return x


def _inf_where_valid(x, a):
    x[0, 3, 2] = -np.inf
    return x


def _set_conf(value):
    def fn(x, a):
        x[2, 7, 2] = value
        return x

    return fn


def _scale_rot(x, a):
    x[5, 0] *= 2.0
    return x


BAD = {
    "imu_ori_shape": (_corrupt("imu_ori", lambda x, a: x[:, :, 0]), ["imu_ori", "shape"]),
    "imu_ori_five_sensors": (_corrupt("imu_ori", lambda x, a: x[:, :5]), ["imu_ori", "shape"]),
    "kp2d_shape": (_corrupt("kp2d", lambda x, a: x[:, :17]), ["kp2d", "shape"]),
    "kp2d_no_confidence": (_corrupt("kp2d", lambda x, a: x[..., :2]), ["kp2d", "shape"]),
    "imu_acc_nan": (_corrupt("imu_acc", _nan_where_valid), ["imu_acc", "NaN", "imu_valid"]),
    "imu_acc_inf": (_corrupt("imu_acc", _inf_where_valid), ["imu_acc", "inf"]),
    "confidence_above_1": (_corrupt("kp2d", _set_conf(1.5)), ["kp2d", "confidence", "[0, 1]"]),
    "confidence_negative": (_corrupt("kp2d", _set_conf(-0.2)), ["kp2d", "confidence", "[0, 1]"]),
    "non_rotation": (_corrupt("imu_ori", _scale_rot), ["imu_ori", "rotation"]),
    "missing_kp2d": (lambda a: a.pop("kp2d"), ["kp2d", "missing"]),
    "missing_imu_valid": (lambda a: a.pop("imu_valid"), ["imu_valid", "missing"]),
    "wrong_format": (_corrupt("format", lambda x, a: np.array("diffcap-capture")),
                     ["format", "diffcap-capture"]),
    "no_format": (lambda a: a.pop("format"), ["format"]),
    "version_2": (_corrupt("version", lambda x, a: np.array(2)), ["version 2"]),
    "version_text": (_corrupt("version", lambda x, a: np.array("one")), ["version", "integer"]),
    "fps_text": (_corrupt("fps", lambda x, a: np.array("sixty")), ["fps", "number"]),
    "fps_zero": (_corrupt("fps", lambda x, a: np.array(0.0)), ["fps", "positive"]),
    "meta_not_json": (_corrupt("meta", lambda x, a: np.array("{oops")), ["meta", "JSON"]),
    "imu_valid_shape": (_corrupt("imu_valid", lambda x, a: x[:, :5]), ["imu_valid", "shape"]),
    "imu_valid_float": (_corrupt("imu_valid", lambda x, a: x.astype(np.float32)), ["imu_valid", "bool"]),
    "gt_joints_shape": (_corrupt("gt_joints", lambda x, a: x[:-1]), ["gt_joints", "shape"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_names_key_and_problem(rec, tmp_path, case):
    arrays = _raw(rec, tmp_path)
    edit, words = BAD[case]
    edit(arrays)
    msg = _load_error(_write(tmp_path, arrays))
    for w in words:
        assert w in msg, (case, msg)


def test_nan_allowed_where_sensor_invalid(rec, tmp_path):
    arrays = _raw(rec, tmp_path)
    arrays["imu_valid"][4, 1] = False
    arrays["imu_acc"][4, 1] = np.nan
    arrays["imu_ori"][4, 1] = np.nan
    back = Recording.load(_write(tmp_path, arrays))
    assert np.isnan(back.imu_acc[4, 1]).all() and not back.imu_valid[4, 1]
    # ... but not in another sensor of the same frame
    arrays["imu_acc"][4, 2, 1] = np.nan
    assert "sensor 2" in _load_error(_write(tmp_path, arrays, "bad2.npz"))


def test_empty_file(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    assert "npz" in _load_error(path)


def test_text_file(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("this is not a recording\n")
    assert "npz" in _load_error(path)


def test_npy_file_named_npz(tmp_path):
    path = tmp_path / "array.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.zeros((4, 3)))
    assert "npz" in _load_error(path)


def test_truncated_npz(rec, tmp_path):
    path = rec.save(tmp_path / "r.npz")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    _load_error(path)


def test_missing_file(tmp_path):
    assert "not found" in _load_error(tmp_path / "nope.npz")


def test_without_truth_keeps_the_sensors_and_drops_the_skeleton_and_truth(rec):
    truth = {"rest_offsets", "gt_local_rot", "gt_trans", "gt_joints", "joint_valid"}
    assert all(getattr(rec, k) is not None for k in truth - {"joint_valid"})  # the synthesis has them
    bare = rec.without_truth()
    assert all(getattr(bare, k) is None for k in truth) and not bare.has_ground_truth
    for f in fields(Recording):
        if f.name not in truth:
            a, b = getattr(rec, f.name), getattr(bare, f.name)
            assert (np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b), f.name
