"""The wire protocol: exact round trips, and one named error per malformed message."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from diffcap.geometry import axis_angle_to_matrix
from diffcap.live.protocol import (
    VERSION,
    Bye,
    Hello,
    ImuSample,
    KpSample,
    LineFramer,
    ProtocolError,
    encode,
    imu_msg,
    kp_msg,
    parse,
    parse_pose,
    pose_msg,
)

EYE = np.eye(3).tolist()
HELLO = {"type": "hello", "version": VERSION, "role": "source", "image_size": [640, 480], "cam_R": EYE,
         "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]]}


def _rotations(n: int, seed: int = 0) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    return axis_angle_to_matrix(torch.randn(n, 3, generator=g)).numpy().astype(np.float32)


def _sensor(**kw) -> dict:
    return {"ori": EYE, "acc": [0.0, 0.0, 0.0], "valid": True, **kw}


def _imu(**kw) -> dict:
    return {"type": "imu", "timestamp": 0.5, "sensors": [_sensor() for _ in range(6)], **kw}


def _kp(**kw) -> dict:
    return {"type": "kp", "timestamp": 0.5, "kp": [[1.0, 2.0, 0.5]] * 33, **kw}


def test_imu_and_kp_round_trip_exactly():
    ori, acc = _rotations(6), np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)
    valid = np.array([True, True, False, True, True, True])
    ori_sent = ori.copy()
    ori_sent[2] = np.nan  # a dropped sensor's values are not sent
    msg = parse(encode(imu_msg(1.25, ori_sent, acc, valid)))
    assert isinstance(msg, ImuSample) and msg.timestamp == 1.25 and msg.sensors == tuple(range(6))
    assert np.array_equal(msg.valid, valid)
    assert np.array_equal(msg.ori[valid], ori[valid]) and np.array_equal(msg.acc[valid], acc[valid])
    assert np.array_equal(msg.ori[2], np.eye(3)) and np.array_equal(msg.acc[2], np.zeros(3))
    kp = np.random.default_rng(1).uniform(0, 1, size=(33, 3)).astype(np.float32)
    got = parse(encode(kp_msg(2.0, kp)))
    assert isinstance(got, KpSample) and np.array_equal(got.kp, kp)


def test_single_sensor_imu_message():
    msg = parse(json.dumps({"type": "imu", "timestamp": 3, "sensor": 5, "ori": EYE, "acc": [0, 1, 2]}))
    assert msg.sensors == (5,) and msg.valid.tolist() == [True] and msg.acc[0].tolist() == [0, 1, 2]


def test_hello_defaults_and_roles():
    h = parse(json.dumps(HELLO))
    assert isinstance(h, Hello) and h.role == "source" and h.use_camera and not h.subscribe
    assert h.image_size == (640, 480) and h.K[0, 2] == 320
    sub = parse(json.dumps({"type": "hello", "version": VERSION, "role": "subscriber", "joints": False}))
    assert sub.role == "subscriber" and not sub.joints
    imu_only = parse(json.dumps({"type": "hello", "version": VERSION, "role": "source", "use_camera": False}))
    assert imu_only.K is None and imu_only.cam_R is None
    assert isinstance(parse(b'{"type": "bye"}'), Bye)


def test_pose_round_trip_within_1e5():
    local = torch.from_numpy(_rotations(24, seed=3))
    trans, joints = torch.tensor([0.1, 0.9, -2.0]), torch.randn(24, 3)
    line = encode(pose_msg(7, 42, 0.7, local, trans, joints, 0.8))
    d = json.loads(line)
    assert d["type"] == "pose" and len(d["local_rot"]) == 24 and len(d["local_rot"][0]) == 4
    p = parse_pose(d)
    assert (p.source, p.frame, p.timestamp, p.confidence) == (7, 42, 0.7, 0.8)
    assert torch.allclose(p.local_rot, local, atol=1e-5)
    assert torch.allclose(p.trans, trans, atol=1e-6) and torch.allclose(p.joints, joints, atol=1e-6)


def test_non_finite_output_becomes_null_not_invalid_json():
    joints = torch.zeros(24, 3)
    joints[3, 1] = float("nan")
    line = encode(pose_msg(1, 0, 0.0, torch.eye(3).expand(24, 3, 3), torch.zeros(3), joints, 0.0))
    assert b"NaN" not in line and json.loads(line)["joints"][3] == [0.0, None, 0.0]


BAD = [
    (b"{not json", "message", "bad JSON"),
    (b"\xff\xfe", "message", "UTF-8"),
    (b"[1, 2]", "message", "JSON object"),
    (json.dumps({"type": "jump"}), "type", "unknown message type"),
    (json.dumps({**HELLO, "version": 2}), "version", "unsupported version"),
    (json.dumps({k: v for k, v in HELLO.items() if k != "version"}), "version", "required"),
    (json.dumps({**HELLO, "role": "viewer"}), "role", "expected one of"),
    (json.dumps({**HELLO, "fps": 30}), "fps", "60 fps"),
    (json.dumps({**HELLO, "K": [[1, 0], [0, 1]]}), "K", "expected 3 entries"),
    (json.dumps({**HELLO, "cam_R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}), "cam_R", "not a rotation"),
    (json.dumps({**HELLO, "image_size": [640]}), "image_size", "expected 2 entries"),
    (json.dumps(_imu(timestamp="now")), "timestamp", "seconds"),
    (json.dumps(_imu(sensors=[_sensor()] * 5)), "sensors", "6 sensor"),
    (json.dumps(_imu(sensors=[_sensor()] * 2 + [_sensor(ori=[[1, 0, 0]] * 2)] + [_sensor()] * 3)),
     "sensors[2].ori", "expected 3 entries"),
    (json.dumps(_imu(sensors=[_sensor(acc=[0, float("nan"), 0])] + [_sensor()] * 5)),
     "sensors[0].acc", "NaN/inf"),
    (json.dumps(_imu(sensors=[_sensor(acc=[0, "1", 0])] + [_sensor()] * 5)), "sensors[0].acc[1]", "number"),
    (json.dumps(_imu(sensors=[_sensor(valid="yes")] + [_sensor()] * 5)), "sensors[0].valid", "true or false"),
    (json.dumps({"type": "imu", "timestamp": 0, "sensor": 6, "ori": EYE, "acc": [0, 0, 0]}),
     "sensor", "index"),
    (json.dumps(_kp(kp=[[1.0, 2.0, 0.5]] * 32)), "kp", "expected 33 entries"),
    (json.dumps(_kp(kp=[[1.0, 2.0, 1.5]] * 33)), "kp[0][2]", "[0, 1]"),
    (json.dumps(_kp(kp=[[None, 2.0, 0.5]] * 33)), "kp[0]", "finite"),
]


@pytest.mark.parametrize("line, field, problem", BAD)
def test_malformed_message_names_field_and_problem(line, field, problem):
    with pytest.raises(ProtocolError) as e:
        parse(line)
    assert e.value.field == field and problem in e.value.problem, str(e.value)
    assert e.value.fatal == (field == "version")


def test_invalid_sensor_may_carry_nan_and_missing_keypoints_null():
    dropped = _sensor(ori=None, acc=[float("nan")] * 3, valid=False)
    msg = parse(json.dumps(_imu(sensors=[dropped] + [_sensor()] * 5)))
    assert msg.valid.tolist() == [False] + [True] * 5
    kp = parse(json.dumps(_kp(kp=[[None, None, 0.0]] + [[1.0, 2.0, 0.5]] * 32)))
    assert kp.kp[0].tolist() == [0.0, 0.0, 0.0]


def test_line_framer_splits_chunks_and_skips_an_overlong_line():
    f = LineFramer(max_line=16)
    assert f.feed(b'{"a":1}\r\n{"b"') == [b'{"a":1}']
    assert f.feed(b':2}\n\n') == [b'{"b":2}']
    out = f.feed(b"x" * 20)
    assert len(out) == 1 and isinstance(out[0], ProtocolError) and "longer than 16" in out[0].problem
    assert f.feed(b"yyyy\n{}\n") == [b"{}"]  # the tail of the long line is dropped, not parsed
    out = f.feed(b"z" * 17 + b"\nok\n")
    assert isinstance(out[0], ProtocolError) and out[1:] == [b"ok"]


def test_absurd_timestamps_and_magnitudes_are_refused():
    """1e308 s would freeze the frame clock (t0 + k/60 == t0); 1e308 m/s^2 overflows float32."""
    import pytest as _pytest

    from diffcap.live.protocol import ProtocolError as _PE
    from diffcap.live.protocol import parse as _parse

    with _pytest.raises(_PE, match="timestamp.*out of range"):
        _parse('{"type": "kp", "timestamp": 1e308, "kp": []}')
    msg = {"type": "imu", "timestamp": 0.0, "sensor": 2, "ori": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
           "acc": [0, 1e308, 0], "valid": True}
    import json as _json

    with _pytest.raises(_PE, match=r"acc\[1\].*out of range"):
        _parse(_json.dumps(msg))
    with _pytest.raises(_PE, match="malformed|type"):
        _parse('{"type": ["imu"]}')
