"""The detector model against ``../shared/REFERENCE.md``, "A real detector, measured".

The statistics are measured the way the REFERENCE measured them: per sequence, per landmark and
axis, in the body's heading frame taken here from the pelvis (independent of the model's own
heading), on 40 draws of a 60 s generated walk.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.geometry import matrix_to_axis_angle
from diffcap.indices import MEDIAPIPE_INDEX
from diffcap.sensors.camera import Camera, intrinsics, look_at_rotation
from diffcap.sensors.conditions import detect, get_condition
from diffcap.sensors.detector import (
    GROSS_LANDMARKS,
    LEG_PAIRS,
    MEDIAPIPE_STUDIO,
    SIDE,
    Misses,
    delayed,
    detector_errors,
    draw_detector,
    group_of,
)
from diffcap.sensors.keypoints import landmarks_from_body

# The REFERENCE table (cm; lateral toward the landmark's side / up / forward; frames at 60 fps):
# per axis the range of the constant bias's median, of its spread between sequences; the range
# of the time-varying sd; of the correlation time.
TABLE = {
    "shoulders": (((-0.2, 0.6), (-1.5, -1.0), (-0.8, 0.1)), ((1.0, 1.5), (2.3, 2.3), (1.0, 1.8)),
                  (2.3, 2.7), (50, 80)),
    "elbows": (((-1.1, -0.5), (0.4, 1.8), (-0.1, -0.1)), ((1.4, 1.4), (1.2, 1.2), (0.7, 1.7)),
               (2.2, 2.7), (17, 19)),
    "wrists": (((-0.7, 0.1), (-0.5, 0.5), (0.2, 0.3)), ((1.3, 1.6), (1.0, 1.0), (1.6, 1.8)),
               (2.1, 2.9), (9, 9)),
    "hips": (((-0.2, 0.2), (0.4, 0.5), (-0.7, -0.2)), ((1.3, 1.5), (1.2, 1.3), (1.2, 1.8)),
             (2.0, 2.7), (58, 76)),
    "knees": (((-0.7, -0.4), (1.7, 1.7), (0.0, 0.0)), ((1.2, 1.4), (1.4, 1.5), (0.7, 1.4)),
              (2.0, 2.7), (12, 13)),
    "ankles": (((-0.1, 0.2), (1.8, 1.8), (0.7, 0.9)), ((1.1, 1.2), (1.5, 1.5), (1.7, 1.8)),
               (2.0, 2.5), (9, 9)),
}
SEQUENCES, SECONDS = 40, 60.0
FOCAL = 1500.0


def _camera_at(centre: torch.Tensor, yaw: float, distance: float = 5.0) -> Camera:
    eye = centre + torch.tensor([distance * math.sin(yaw), 0.6, distance * math.cos(yaw)])
    R = look_at_rotation(eye, centre)
    return Camera(intrinsics(FOCAL, 1920, 1080), R, -(R @ eye), 1920, 1080)


@pytest.fixture(scope="module")
def body():
    glob, joints = procedural_walk(SECONDS, seed=3).fk()
    return glob, joints, landmarks_from_body(glob, joints)


@pytest.fixture(scope="module")
def measured(body):
    """Per sequence and landmark the heading-frame error (cm) and gross-error frames of 40 draws."""
    glob, joints, lm = body
    cam = _camera_at(joints[:, 0].mean(0), 0.0)
    left = glob[:, 0, :, 0] * torch.tensor([1.0, 0.0, 1.0])
    left = torch.nn.functional.normalize(left, dim=-1)
    up = torch.tensor([0.0, 1.0, 0.0]).expand_as(left)
    heading = torch.stack([left, up, torch.linalg.cross(left, up)], -2)
    draws, errors, gross = [], [], []
    for seed in range(SEQUENCES):
        d = draw_detector(MEDIAPIPE_STUDIO, lm.shape[0], 60.0, torch.Generator().manual_seed(seed))
        e = torch.einsum("tpb,tab->tpa", detector_errors(d, lm, cam), heading)
        errors.append(e * torch.stack([SIDE, torch.ones(33), torch.ones(33)], -1) * 100)
        gross.append(d.gross.abs().sum(-1) > 0)
        draws.append(d)
    return draws, torch.stack(errors), torch.stack(gross)


def _correlation_time(x: torch.Tensor) -> float:
    """Lag (frames, interpolated) where the mean autocorrelation of x (seq, time, ch) falls to 1/e."""
    x = x - x.mean(1, keepdim=True)
    n = x.shape[1]
    f = torch.fft.rfft(x.double(), 2 * n, dim=1)
    acf = torch.fft.irfft(f * f.conj(), 2 * n, dim=1)[:, :n] / torch.arange(n, 0, -1)[:, None]
    acf = (acf / acf[:, :1]).mean((0, 2))
    k = int((acf < math.exp(-1)).nonzero()[0])
    return k - 1 + float((acf[k - 1] - math.exp(-1)) / (acf[k - 1] - acf[k]))


@pytest.mark.parametrize("group", list(TABLE))
def test_bias_drift_and_correlation_time_follow_the_table(measured, group):
    _, errors, gross = measured
    medians, spreads, (sd_lo, sd_hi), (tau_lo, tau_hi) = TABLE[group]
    lms = [i for i in range(33) if group_of(i) == group]
    assert len(lms) == 2
    e = errors[:, :, lms].transpose(1, 2).reshape(-1, errors.shape[1], 3)  # (seq x side, time, 3)
    ok = (~gross[:, :, lms]).transpose(1, 2).reshape(-1, errors.shape[1], 1).float()
    bias = (e * ok).sum(1) / ok.sum(1)
    for axis in range(3):
        lo, hi = medians[axis]
        assert lo - 0.6 <= float(bias[:, axis].median()) <= hi + 0.6, (group, axis, bias[:, axis].median())
        lo, hi = spreads[axis]
        assert lo / 1.25 <= float(bias[:, axis].std()) <= hi * 1.25, (group, axis, bias[:, axis].std())
    drift = (((e - bias[:, None]) ** 2 * ok).sum(1) / (ok.sum(1) - 1)).sqrt().mean(0)
    assert ((drift >= sd_lo * 0.95) & (drift <= sd_hi * 1.05)).all(), (group, drift)
    tau = _correlation_time(e * ok)
    assert tau_lo * 0.85 <= tau <= tau_hi * 1.15, (group, tau)


def test_face_hands_and_feet_ride_on_their_carriers(measured):
    _, errors, _ = measured
    i = MEDIAPIPE_INDEX
    for child, carrier in (("left_index", "left_wrist"), ("right_heel", "right_ankle"), ("left_eye", "nose")):
        a, b = errors[:, :, i[child]].reshape(-1), errors[:, :, i[carrier]].reshape(-1)
        assert float(torch.corrcoef(torch.stack([a, b]))[0, 1]) > 0.6, child
    # The face is found better than the limbs (its error is about half the shoulders').
    assert errors[:, :, i["nose"]].std() < 0.75 * errors[:, :, i["left_shoulder"]].std()


def test_clock_offset_and_calibration_error_ranges(measured):
    draws = measured[0]
    clock = torch.tensor([d.clock_offset_frames for d in draws])
    assert ((clock.abs() >= 1.0) & (clock.abs() <= 3.0)).all()
    assert (clock > 0).sum() >= 10 and (clock < 0).sum() >= 10  # video late and early
    focal = torch.tensor([d.focal_scale for d in draws])
    assert ((focal - 1).abs() <= 0.03).all() and focal.min() < 0.98 and focal.max() > 1.02
    angle = torch.stack([matrix_to_axis_angle(d.calib_rotation.double()).norm() for d in draws]).rad2deg()
    assert (angle <= 2.0 + 1e-4).all() and angle.max() > 1.5 and angle.median() > 0.5


def test_misses_are_whole_frame_runs_on_a_minority_of_views(measured, walk, camera):
    draws = measured[0]
    with_misses = [d for d in draws if d.missed.any()]
    assert 0.08 <= len(with_misses) / len(draws) <= 0.45  # "none on most views"
    for d in with_misses:
        m = d.missed.int()
        starts = (torch.diff(m, prepend=torch.zeros(1, dtype=m.dtype)) == 1).nonzero()[:, 0]
        ends = (torch.diff(m, append=torch.zeros(1, dtype=m.dtype)) == -1).nonzero()[:, 0]
        lengths = ends - starts + 1
        assert ((lengths >= 3) & (lengths <= 60)).all(), lengths  # 0.05-0.5 s (two may touch)
    # In the detections a missed frame is a frame without anyone: all 33 points at confidence 0.
    lm = landmarks_from_body(*walk.fk())
    often = replace(MEDIAPIPE_STUDIO, misses=Misses(chance=1.0, runs_per_min=12.0))
    cond = replace(get_condition("clean"), detector=often)
    kp, d = detect(lm, camera, cond, torch.Generator().manual_seed(0))
    assert d.missed.any()
    assert torch.equal((kp[..., 2] == 0).all(-1), d.missed)


@pytest.fixture(scope="module")
def views(body):
    """Clean detections of the walk from 8 directions at 5 m, with their draws."""
    glob, joints, lm = body
    lm = lm[:1800]
    out = []
    for seed in range(8):
        cam = _camera_at(joints[:1800, 0].mean(0), seed * math.pi / 4)
        kp, d = detect(lm, cam, "clean", torch.Generator().manual_seed(seed))
        out.append((cam, kp, d))
    return lm, out


def test_image_errors_and_gross_error_rate(views):
    lm, out = views
    per_group: dict[str, list[torch.Tensor]] = {}
    gross = confident = 0
    limbs = list(GROSS_LANDMARKS[1:])  # the 12 limb landmarks (the nose carries the face)
    for cam, kp, d in out:
        assert not d.wrong_person.any()
        uv, depth = cam.project(delayed(lm, d.clock_offset_frames))
        ok = kp[..., 2] > 0
        cm = (kp[..., :2] - uv).norm(dim=-1) * depth / FOCAL * 100  # at the landmark's depth
        gross += int((cm[:, limbs][ok[:, limbs]] > 25).sum())
        confident += int(ok[:, limbs].sum())
        for i in limbs:
            per_group.setdefault(group_of(i), []).append(cm[:, i][ok[:, i]])
    # Gross errors (> 25 cm) on 0-1 % of the confident limb landmarks.
    assert 0.001 <= gross / confident <= 0.01, gross / confident
    # Median image error per landmark group: 7-15 px on good views, here as a 1080p camera of
    # f = 1500 px at 5 m sees it (cm at the landmark's depth * 3 px / cm).
    for group, errs in per_group.items():
        px = float(torch.cat(errs).median()) * FOCAL / 500
        assert 7.0 <= px <= 15.0, (group, px)


def test_detections_are_the_delayed_landmarks_plus_the_model_errors(views):
    lm, out = views
    cam, kp, d = out[0]
    ok = kp[..., 2] > 0
    truth = delayed(lm, d.clock_offset_frames)
    uv, _ = cam.project(truth + detector_errors(d, truth, cam))
    res = (kp[..., :2] - uv).norm(dim=-1)[ok]
    assert float(res.median()) < 1.0  # the official N(0, 0.003 (1 - c)) jitter is all that is left
    uv_now, _ = cam.project(lm + detector_errors(d, lm, cam))
    assert float((kp[..., :2] - uv_now).norm(dim=-1)[ok].median()) > 2 * float(res.median())


def test_wrong_person_takes_the_detection_for_a_stretch(walk, camera):
    lm, cam = landmarks_from_body(*walk.fk()), camera
    clean, _ = detect(lm, cam, "clean", torch.Generator().manual_seed(4))
    for spec, share in (("wrong-person", 0.4), ("wrong-person:0.75", 0.75)):
        kp, d = detect(lm, cam, spec, torch.Generator().manual_seed(4))
        wrong = d.wrong_person
        assert abs(float(wrong.float().mean()) - share) < 0.01
        assert wrong[1:].int().diff().abs().sum() <= 2  # one contiguous stretch
        assert torch.equal(kp[~wrong], clean[~wrong])  # the same detector otherwise
        seen = kp[wrong][..., 2] > 0
        assert seen.float().mean() > 0.9 and kp[wrong][..., 2][seen].median() > 0.85  # confidently
        uv, depth = cam.project(delayed(lm, d.clock_offset_frames)[wrong])
        off = ((kp[wrong][..., :2] - uv).norm(dim=-1) * depth / cam.K[0, 0])[seen]
        assert float(off.median()) > 0.5  # metres: someone else


def test_swap_legs_exchanges_left_and_right_leg_for_stretches(walk, camera):
    lm, cam = landmarks_from_body(*walk.fk()), camera
    clean, _ = detect(lm, cam, "clean", torch.Generator().manual_seed(5))
    kp, d = detect(lm, cam, "swap-legs", torch.Generator().manual_seed(5))
    swap = d.swap_legs
    assert abs(float(swap.float().mean()) - 0.3) < 0.01 and swap[1:].int().diff().abs().sum() >= 4
    assert torch.equal(kp[~swap], clean[~swap])
    for a, b in LEG_PAIRS:
        both = (kp[swap][:, a, 2] > 0) & (clean[swap][:, b, 2] > 0)
        gap = (kp[swap][:, a, :2] - clean[swap][:, b, :2]).norm(dim=-1)[both]
        assert float(gap.max()) < 5.0  # the other leg's point (up to the per-label jitter)
    hips = list(range(23, 25))
    assert torch.equal(kp[swap][:, hips, :2], clean[swap][:, hips, :2])


def test_fault_parameters_are_checked():
    assert get_condition("swap-legs:0.5").detector.swap_legs.fraction == (0.5, 0.5)
    assert get_condition("wrong-person").detector.wrong_person.chance == 1.0
    assert get_condition("clean").detector.wrong_person.chance == pytest.approx(1 / 32)
    for bad in ("wrong-person:0", "wrong-person:1.5", "swap-legs:x", "occluded:0.3"):
        with pytest.raises(ValueError):
            get_condition(bad)
