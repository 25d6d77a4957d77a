"""``--body estimate``: the bones from the capture's own data. Known cases pin the camera cue
(metres, world Y up, floor y = 0), the prior, the JDM proportions and the proportions the
keypoints measure; captures show it never
reads a Recording's ground truth or skeleton, and that the stream estimates causally."""

import copy
import json
from dataclasses import replace
from importlib import resources

import numpy as np
import pytest
import torch

from diffcap.body.skeleton import Skeleton, forward_kinematics
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.errors import InputError
from diffcap.geometry import axis_rotation
from diffcap.indices import LANDMARK_JOINTS, NUM_KPTS
from diffcap.inference.body_estimate import (
    BodyEstimateConfig,
    BodyEstimator,
    body_summary,
    rest_directions,
    rest_lengths,
    stature_of,
)
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.inference.refine import RefineConfig
from diffcap.sensors.camera import Camera, intrinsics, look_at_rotation

NEUTRAL = Skeleton.smpl_neutral().offsets


def standing_case(size: float, eye=(0.0, 1.5, 4.0), frames: int = 60):
    """A subject of ``size`` x the neutral body standing in the rest pose, its lower ankle
    ``ankle_m`` above the floor, seen by a camera at ``eye`` (world metres): (JDM joints at the NEUTRAL size
    in the root frame, root orientations, pixel keypoints, camera)."""
    rest = forward_kinematics(torch.eye(3).expand(1, 24, 3, 3), NEUTRAL)[1][0]  # pelvis at 0
    lift = BodyEstimateConfig().ankle_m - size * rest[[7, 8], 1].min()
    world = size * rest + torch.tensor([0.0, lift, 0.0])
    eye_t = torch.tensor(eye)
    R = look_at_rotation(eye_t, world[0])
    cam = Camera(intrinsics(1200.0, 1920, 1080), R, -R @ eye_t, 1920, 1080)
    uv, depth = cam.project(world)
    assert (depth > 0).all()
    kp = np.zeros((frames, NUM_KPTS, 3))
    for lm, j in LANDMARK_JOINTS.items():
        kp[:, lm, :2], kp[:, lm, 2] = uv[j].numpy(), 0.95
    joints_root = rest[1:].expand(frames, 23, 3)
    return joints_root, torch.eye(3).expand(frames, 3, 3), kp, cam


@pytest.mark.parametrize("size", [0.85, 1.0, 1.2])
@pytest.mark.parametrize("eye, share", [((0.0, 1.5, 4.0), 0.5), ((0.0, 3.0, 3.0), 0.2)])
def test_the_camera_and_the_floor_measure_the_size(size, eye, share):
    joints_root, root, kp, cam = standing_case(size, eye)
    est = BodyEstimator(cam.K, cam.R, cam.t)
    est.update(joints_root, root, kp)
    e = est.estimate()
    assert e.camera_frames == 60 and e.camera_size == pytest.approx(size, abs=0.003)
    # The posterior lies between the prior (1) and the cue, nearer the cue the steeper the
    # camera looks down at the ankles (its pitch error, 1.5 deg, over the rays' slope: 7 % sd
    # from 1.5 m high and 4 m away, 2.6 % from 3 m high and 3 m away; the prior's sd is 10 %).
    tol = 0.003  # the cue's histogram bin
    assert min(1.0, size) - tol <= e.size <= max(1.0, size) + tol
    assert abs(e.size - size) <= share * abs(1.0 - size) + tol
    assert e.size_sd < BodyEstimateConfig().prior_sd
    lengths = e.offsets.norm(dim=-1)
    assert torch.allclose(lengths, NEUTRAL.norm(dim=-1) * e.size, atol=1e-5)  # neutral proportions
    assert e.stature_m == pytest.approx(1.70 * e.size)


def test_a_camera_at_the_feet_or_an_uncalibrated_one_gives_no_size():
    joints_root, root, kp, low = standing_case(1.2, eye=(0.0, 0.05, 4.0))  # at ankle height
    for est in (BodyEstimator(low.K, low.R, low.t), BodyEstimator()):
        est.update(joints_root, root, kp)
        e = est.estimate()
        assert e.camera_size is None and e.size == pytest.approx(1.0)  # the JDM's (here the neutral's)
        assert e.size_sd == pytest.approx(BodyEstimateConfig().prior_sd)


def test_bones_blend_the_jdm_and_the_neutral_body():
    # A JDM whose forearms are 20 % longer than the neutral's and everything else 10 % shorter.
    scale = torch.full((24,), 0.9)
    scale[[20, 21]] = 1.2
    offsets = NEUTRAL * scale[:, None]
    J = forward_kinematics(torch.eye(3).expand(1, 24, 3, 3), offsets)[1][0]
    neutral = NEUTRAL.norm(dim=-1)[1:]
    jdm = offsets.norm(dim=-1)[1:]
    for w in (1.0, 0.5, 0.0):
        est = BodyEstimator(config=BodyEstimateConfig(jdm_proportions=w))
        est.update(J[1:].expand(5, 23, 3), torch.eye(3).expand(5, 3, 3))
        e = est.estimate()
        # No camera: bone by bone the JDM's lengths and the neutral body's, blended (metres).
        want = w * jdm + (1 - w) * neutral
        assert torch.allclose(e.offsets.norm(dim=-1)[1:], want, atol=1e-5)
        assert e.size == pytest.approx(float(want[:21].sum() / neutral[:21].sum()), rel=1e-5)
    assert BodyEstimateConfig().jdm_proportions == 0.5
    assert BodyEstimator().estimate().frames == 0  # before any frame: the neutral body


def test_the_checkpoints_rest_lengths_are_the_prior_of_the_rigs_conventions():
    """``capture.rest_lengths`` (the training rigs' mean bones) stand where the neutral body's
    lengths stood for the bones that are a rig's convention (pelvis -> hips, the spine, the
    neck, the collars): bone by bone half the JDM's and half theirs; the limbs, the size's
    scale and the body the refinement fits on stay the neutral blend's."""
    scale = torch.full((24,), 0.9)
    scale[[20, 21]] = 1.2
    J = forward_kinematics(torch.eye(3).expand(1, 24, 3, 3), NEUTRAL * scale[:, None])[1][0]
    jdm = (NEUTRAL * scale[:, None]).norm(dim=-1).double()
    neutral = NEUTRAL.norm(dim=-1).double()
    rig = 0.5 * neutral  # every bone half the neutral's: only the conventions' may take it
    rig[12] = 0.08  # spine3 -> neck: Bandai-Namco's 8 cm, the neutral body's 22
    est = BodyEstimator(lengths=rig.numpy())
    est.update(J[1:].expand(5, 23, 3), torch.eye(3).expand(5, 3, 3))
    e = est.estimate()
    convention = torch.tensor([1, 2, 3, 6, 9, 12, 13, 14, 15, 16, 17])
    want = 0.5 * jdm + 0.5 * neutral
    want[convention] = 0.5 * jdm[convention] + 0.5 * rig[convention]
    assert torch.allclose(e.offsets.norm(dim=-1).double()[1:], want[1:], atol=1e-5)
    assert e.offsets.norm(dim=-1)[12] == pytest.approx(0.5 * 0.9 * 0.216 + 0.04, abs=1e-3)
    # the refinement's body: the neutral blend (what the estimator without rest lengths gives)
    plain = BodyEstimator()
    plain.update(J[1:].expand(5, 23, 3), torch.eye(3).expand(5, 3, 3))
    assert e.fit_offsets is not None and torch.equal(e.fit_offsets, plain.estimate().offsets)
    assert e.track_offsets is not None and torch.equal(e.track_offsets, plain.estimate().offsets)
    assert plain.estimate().fit_offsets is None and plain.estimate().track_offsets is None
    # the size reported is the capture's bones' total against the neutral body's
    assert e.size == pytest.approx(float(want[1:22].sum() / neutral[1:22].sum()), rel=1e-5)


def test_a_capture_builds_on_the_checkpoints_rest_lengths(model, rec):
    """Two checkpoints alike but for the prior's spine3 -> neck: without a camera (no size cue,
    no measured proportions) each capture's bone is half the JDM's and half its prior's, so the
    two differ by half the priors' difference, offline and streamed."""
    neck = {}
    for length in (0.08, 0.20):
        m = copy.deepcopy(model)
        rig = NEUTRAL.norm(dim=-1).double().numpy().copy()
        rig[12] = length
        m.capture_defaults = {"rest_lengths": rig.tolist()}
        for mode in ("sequence", "stream"):
            cap = Pipeline(m, CaptureConfig(method="diffcap-no-camera", mode=mode)).capture(stripped(rec))
            neck[length, mode] = float(cap.offsets[12].norm())
    for mode in ("sequence", "stream"):
        assert neck[0.20, mode] - neck[0.08, mode] == pytest.approx(0.06, abs=1e-5), mode


def test_the_rest_lengths_change_the_bones_not_the_pose_or_the_root(model, rec):
    """With the camera (the size cue, the measured proportions, the refinement, the translation's
    camera fix): the checkpoint's ``rest_lengths`` give the capture other torso bones, and the
    same rotations and root path — the refinement fits, and the translation walks on, the body
    estimated without them (``fit_offsets``, ``track_offsets``)."""
    caps = {}
    for length in (None, 0.08):
        m = copy.deepcopy(model)
        if length is not None:
            rig = NEUTRAL.norm(dim=-1).double().numpy().copy()
            rig[[12, 16, 17]] = length  # the neck and the collar -> shoulder bones
            m.capture_defaults = {"rest_lengths": rig.tolist()}
        for mode in ("sequence", "stream"):
            caps[length, mode] = Pipeline(m, CaptureConfig(mode=mode)).capture(stripped(rec))
    for mode in ("sequence", "stream"):
        plain, rigged = caps[None, mode], caps[0.08, mode]
        assert plain.body.proportion_frames > 0 and rigged.body.track_offsets is not None, mode
        assert torch.equal(plain.local_rot, rigged.local_rot) and torch.equal(plain.trans, rigged.trans), mode
        assert float(rigged.offsets[12].norm()) < float(plain.offsets[12].norm()) - 0.02, mode
        assert torch.allclose(rigged.offsets[[4, 5, 7, 8, 18, 19, 20, 21]],
                              plain.offsets[[4, 5, 7, 8, 18, 19, 20, 21]], atol=0.01), mode  # the limbs
    assert torch.allclose(BodyEstimator().estimate().offsets, NEUTRAL, atol=1e-6)


def test_a_measured_stature_is_the_skeletons_and_the_walk_keeps_its_legs(model, rec):
    """``--body height:M`` on a checkpoint whose rigs have a short neck (8 cm against the neutral
    body's 21.6): the capture's skeleton has stature M (metres) and the body the translation walks
    on has its legs; the refinement's body is at the size that gives the walk (the neutral blend's
    torso) stature M, so it is shorter. Without a camera (no measured proportions) the walk and
    the refinement's body are the same neutral blend at two sizes."""
    m = copy.deepcopy(model)
    rig = NEUTRAL.norm(dim=-1).double().numpy().copy()
    rig[12] = 0.08
    m.capture_defaults = {"rest_lengths": rig.tolist()}
    legs = [4, 5, 7, 8]  # thighs, shins
    for mode in ("sequence", "stream"):
        cap = Pipeline(m, CaptureConfig(method="diffcap-no-camera", mode=mode, body="height:1.80")).capture(
            stripped(rec))
        body = cap.body
        assert body.stature_m == pytest.approx(1.80, abs=1e-4), mode
        assert stature_of(cap.offsets) == pytest.approx(1.80, abs=1e-4), mode
        assert body.fit_offsets is not None and body.track_offsets is not None, mode
        assert stature_of(body.fit_offsets) == pytest.approx(1.80, abs=1e-4), mode  # its own torso gives M
        # the walk has the skeleton's legs
        assert torch.allclose(body.track_offsets[legs], cap.offsets[legs], atol=1e-6), mode
        ratio = body.track_offsets.norm(dim=-1)[1:] / body.fit_offsets.norm(dim=-1)[1:]
        assert torch.allclose(ratio, ratio[0].expand_as(ratio), atol=1e-5), mode  # one body, two sizes
        # the walk at the skeleton's size is taller than M by the neck the rigs do not have (half
        # of 21.6 - 8 cm, the JDM's half of the blend keeping the rest): 1.2 % here
        assert float(ratio[0]) == pytest.approx(stature_of(body.track_offsets) / 1.80, abs=1e-4), mode
        assert float(ratio[0]) > 1.005, mode


def test_the_checkpoints_rest_directions_are_the_bones_directions():
    """A checkpoint's ``capture.rest_directions`` (the training rigs' rest offsets' directions)
    orient the estimated bones; their lengths are the same as on the neutral directions."""
    joints_root, root, kp, cam = standing_case(1.1)
    turn = axis_rotation("Z", torch.tensor(0.5)).double().numpy()  # 28.6 deg
    dirs = NEUTRAL.double().numpy() @ turn.T
    dirs = dirs / np.maximum(np.linalg.norm(dirs, axis=-1, keepdims=True), 1e-12)
    got = {}
    for d in (None, dirs):
        est = BodyEstimator(cam.K, cam.R, cam.t, directions=d)
        est.update(joints_root, root, kp)
        got[d is None] = est.estimate().offsets.double()
    assert torch.allclose(got[True].norm(dim=-1), got[False].norm(dim=-1), atol=1e-6)
    unit = got[False][1:] / got[False][1:].norm(dim=-1, keepdim=True)
    assert torch.allclose(unit, torch.from_numpy(dirs[1:]), atol=1e-6)
    assert not torch.allclose(got[True], got[False], atol=1e-2)


_UNIT = [[0.0, 0.0, 0.0]] + [[0.0, 1.0, 0.0]] * 23


_MALFORMED = [("rest_directions", bad, says) for bad, says in [
    (_UNIT[:23], "24 rows"), ([[0.0, 0.0, 0.0]] + [[0.0, 2.0, 0.0]] * 23, "unit"),
    ([[0.0, 0.0, 0.0]] + [[float("nan"), 1.0, 0.0]] * 23, "finite"), ("up", "24 rows"),
    (_UNIT[:3] + [["a", "b", "c"]] + _UNIT[4:], "24 rows"), (_UNIT[:3] + [[0.0, 1.0]] + _UNIT[4:], "24 rows"),
    (_UNIT[:3] + [[True, 0.0, 0.0]] + _UNIT[4:], "24 rows"), ([[5.0, 5.0, 5.0]] + _UNIT[1:], "pelvis")]
] + [("rest_lengths", bad, says) for bad, says in [
    ([0.0] + [0.1] * 22, "24 finite"), ([0.0] + [float("inf")] * 23, "24 finite"), ("long", "24 finite"),
    ([0.0] + [0.1] * 22 + [True], "24 finite"), ([0.1] * 24, "pelvis"),
    ([0.0] + [0.1] * 22 + [0.0], "longer than 0"), ([0.0] + [0.1] * 22 + [1.5], "at most 1 m"),
    ([0.0, 10**400] + [0.1] * 22, "24 finite")]]


@pytest.mark.parametrize("entry, bad, says", _MALFORMED)
def test_a_malformed_capture_entry_names_the_checkpoint(model, entry, bad, says):
    """capture.rest_directions and capture.rest_lengths of config.json: one clear error naming
    the file; a checkpoint without them has none."""
    m = copy.deepcopy(model)
    m.capture_defaults = {entry: bad}
    with pytest.raises(InputError, match=says) as info:
        Pipeline(m, name="ckpt/x")
    assert "ckpt/x: config.json" in str(info.value)
    assert {"rest_directions": rest_directions, "rest_lengths": rest_lengths}[entry](None, "x") is None


def test_a_capture_builds_on_the_checkpoints_rest_directions(model, rec):
    m = copy.deepcopy(model)
    turn = axis_rotation("X", torch.tensor(0.3)).double().numpy()
    dirs = NEUTRAL.double().numpy() @ turn.T
    dirs = dirs / np.maximum(np.linalg.norm(dirs, axis=-1, keepdims=True), 1e-12)
    m.capture_defaults = {"rest_directions": dirs.tolist()}
    for mode in ("sequence", "stream"):
        cap = Pipeline(m, CaptureConfig(mode=mode)).capture(stripped(rec))
        unit = cap.offsets[1:] / cap.offsets[1:].norm(dim=-1, keepdim=True)
        assert torch.allclose(unit.double(), torch.from_numpy(dirs[1:]), atol=1e-5), mode
    neutral = Pipeline(m, CaptureConfig(body="neutral")).capture(stripped(rec))
    assert torch.allclose(neutral.offsets, NEUTRAL, atol=1e-6)  # --body neutral stays the SMPL body


def proportions_case(scale, frames: int = 240, detector=None):
    """A walk with gestures by a subject whose bones are ``scale`` (24,) x the neutral body's,
    seen by a camera 1.5 m high (exact keypoints of its limb joints; with ``detector``, a
    DetectorModel, each landmark moved by its median offset in the body's heading frame, as
    the synthesis places it), and the same motion on the neutral body as the JDM's joints: (JDM
    joints in the root frame with identity root orientations, i.e. world axes, metres; root
    orientations; pixel keypoints; camera)."""
    from diffcap.sensors.detector import detector_errors, draw_detector, landmark_medians

    seq = procedural_walk(seconds=frames / 60, seed=1)
    local = torch.as_tensor(seq.local_rot).float()
    jdm = forward_kinematics(local, NEUTRAL)[1]
    trans = torch.as_tensor(seq.trans).float()[:, None]
    subject = forward_kinematics(local, NEUTRAL * scale[:, None])[1] + trans
    subject[..., 1] -= subject[..., 1].min() - 0.05
    landmarks = torch.zeros(frames, NUM_KPTS, 3)
    for lm, j in LANDMARK_JOINTS.items():
        landmarks[:, lm] = subject[:, j]
    centre = subject[:, 0].mean(0)
    eye = centre + torch.tensor([0.0, 1.5 - float(centre[1]), 5.0])
    R = look_at_rotation(eye, centre)
    cam = Camera(intrinsics(1200.0, 1920, 1080), R, -R @ eye, 1920, 1080)
    if detector is not None:  # the synthesis' own errors, each bias at its median, nothing else
        draw = draw_detector(detector, frames, 60.0, torch.Generator().manual_seed(0))
        draw = replace(draw, bias=landmark_medians(detector), drift=torch.zeros_like(draw.drift),
                       gross=torch.zeros_like(draw.gross))
        landmarks = landmarks + detector_errors(draw, landmarks, cam).float()
    uv, depth = cam.project(landmarks.reshape(-1, 3))
    uv = uv.reshape(frames, NUM_KPTS, 2)
    kp = np.zeros((frames, NUM_KPTS, 3))
    for lm in LANDMARK_JOINTS:
        assert (depth.reshape(frames, NUM_KPTS)[:, lm] > 0).all()
        kp[:, lm, :2], kp[:, lm, 2] = uv[:, lm].numpy(), 0.95
    return (jdm - jdm[:, :1])[:, 1:], torch.eye(3).expand(frames, 3, 3), kp, cam


def arm_to_leg(lengths) -> float:
    """(upper arm + forearm) / (thigh + shin), both sides: a ratio of bone lengths."""
    return float(lengths[[18, 19, 20, 21]].sum() / lengths[[4, 5, 7, 8]].sum())


@pytest.mark.parametrize("arms, legs", [(0.8, 1.1), (1.15, 0.95)])
def test_the_keypoints_measure_the_proportions(arms, legs):
    """The JDM answers in the proportions of the bodies it was trained on (here: the neutral
    body's); the subject's arms and legs are other than that. The keypoints' normal equations
    (the frames' pelvises eliminated) measure the subject's own proportions; without them the
    estimate keeps the neutral's."""
    scale = torch.ones(24)
    scale[[18, 19, 20, 21]], scale[[4, 5, 7, 8]] = arms, legs
    joints_root, root, kp, cam = proportions_case(scale)
    want = arm_to_leg(NEUTRAL.norm(dim=-1) * scale)
    neutral = arm_to_leg(NEUTRAL.norm(dim=-1))
    got = {}
    for on in (True, False):
        est = BodyEstimator(cam.K, cam.R, cam.t, BodyEstimateConfig(proportions=on))
        est.update(joints_root, root, kp)
        got[on] = est.estimate()
        assert est.proportion_frames == (len(kp) if on else 0)
    # Measured: 0.504 for 0.490 and 0.807 for 0.815 (the prior, 15 % a bone, still counts).
    assert abs(arm_to_leg(got[True].offsets.norm(dim=-1)) - want) < 0.1 * abs(neutral - want)
    assert arm_to_leg(got[False].offsets.norm(dim=-1)) == pytest.approx(neutral, rel=1e-4)
    assert abs(want / neutral - 1) > 0.15  # the case is not one the neutral body passes


def test_the_proportions_allow_for_the_detectors_landmark_offsets(monkeypatch):
    """MediaPipe's knees and ankles sit 1.7-1.8 cm above the joints, its hips 0.45 cm, its
    shoulders 1.25 cm below, its elbows 1.1 cm above (the detector model's medians, heading
    frame): taken for the joints, they make the limbs' proportions wrong by up to 2 cm a bone.
    Told the detector (``landmark_bias``), the proportions put each landmark that far from its
    joint: every limb bone then comes out in the right proportion (the size aside). A detector
    whose offsets are all zero gives what no offsets give."""
    from diffcap.sensors import detector as det

    limbs = [4, 5, 7, 8, 18, 19, 20, 21]
    true = NEUTRAL.norm(dim=-1)[limbs].double().numpy()
    joints_root, root, kp, cam = proportions_case(torch.ones(24), detector=det.MEDIAPIPE_STUDIO)

    def shape_error(bias, keypoints=kp):  # worst limb bone off its share of the limbs (the size aside)
        est = BodyEstimator(cam.K, cam.R, cam.t, BodyEstimateConfig(proportions=True, landmark_bias=bias))
        est.update(joints_root, root, keypoints)
        ratio = est.estimate().offsets.norm(dim=-1)[limbs].double().numpy() / true
        return float(np.abs(ratio / ratio.mean() - 1).max()), est.estimate().offsets

    plain, told = shape_error(None)[0], shape_error("mediapipe-studio")[0]
    # Measured: 5.9 % as the joints (the forearms long, the upper arms short); told, exact to 1e-6
    # (noiseless keypoints: the offsets are all there is)
    assert plain > 0.04 and told < 1e-4
    groups = ("shoulders", "elbows", "wrists", "hips", "knees", "ankles")
    zero = replace(det.MEDIAPIPE_STUDIO, name="zero", **{
        g: replace(getattr(det.MEDIAPIPE_STUDIO, g), bias_median=(0.0, 0.0, 0.0)) for g in groups})
    monkeypatch.setitem(det.DETECTOR_MODELS, "zero", zero)
    assert torch.allclose(shape_error("zero")[1], shape_error(None)[1], atol=1e-6)
    with pytest.raises(InputError, match="unknown detector model"):
        BodyEstimator(cam.K, cam.R, cam.t, BodyEstimateConfig(landmark_bias="openpose"))


def test_the_proportions_outvote_a_wrong_wrist_and_keep_the_size_prior():
    """Gross errors on a fifth of the frames (the left wrist 40 cm off in the image plane) move
    the measured proportions little (robust weights), and without a camera cue the size is the
    prior's: the measured proportions keep the prior's leg length."""
    assert not BodyEstimateConfig().proportions  # the estimator measures when asked ...
    assert CaptureConfig().body_proportions  # ... and a capture asks (docs/body.md, "Session 25")
    scale = torch.ones(24)
    scale[[18, 19, 20, 21]] = 0.8
    joints_root, root, kp, cam = proportions_case(scale)
    bad = kp.copy()
    bad[::5, 15, 0] += 0.4 * 1200.0 / 5.0  # about 40 cm at 5 m
    est = BodyEstimator(cam.K, cam.R, cam.t, BodyEstimateConfig(proportions=True))
    est.update(joints_root, root, bad)
    want = arm_to_leg(NEUTRAL.norm(dim=-1) * scale)
    # Measured: 1.9 % off (5.5 % with the kernel opened to 100 m, i.e. plain least squares).
    assert arm_to_leg(est.estimate().offsets.norm(dim=-1)) == pytest.approx(want, rel=0.035)
    legs = [4, 5, 7, 8]
    for camera in (True, False):  # with the camera's size cue, and without (the prior's size)
        args = (cam.K, cam.R, cam.t) if camera else ()
        on, off = (BodyEstimator(*args, config=BodyEstimateConfig(proportions=p)) for p in (True, False))
        for e in (on, off):
            e.update(joints_root, root, bad)
        a, b = on.estimate(), off.estimate()
        assert (a.proportion_frames > 0) == camera and b.proportion_frames == 0
        # The legs (and so the size the translation and the camera cue stand on) are kept.
        assert float(a.offsets[legs].norm(dim=-1).sum()) == pytest.approx(
            float(b.offsets[legs].norm(dim=-1).sum()), rel=1e-5)
        total = float(a.offsets[1:22].norm(dim=-1).sum() / NEUTRAL[1:22].norm(dim=-1).sum())
        assert a.size == pytest.approx(total, rel=1e-5)  # the size it reports is its own total


def test_the_refinement_fits_on_the_body_without_the_measured_proportions():
    """With the proportions measured, the estimate also names the body the refinement fits on:
    the same bones as the estimator without the measurement (on the same frames), not the
    measured ones (docs/body.md, "Session 25"); without the measurement there is none apart."""
    scale = torch.ones(24)
    scale[[18, 19, 20, 21]] = 0.8
    joints_root, root, kp, cam = proportions_case(scale)
    on, off = (BodyEstimator(cam.K, cam.R, cam.t, BodyEstimateConfig(proportions=p)) for p in (True, False))
    for e in (on, off):
        e.update(joints_root, root, kp)
    a, b = on.estimate(), off.estimate()
    assert a.proportion_frames > 0 and b.fit_offsets is None
    assert torch.equal(a.fit_offsets, b.offsets)
    assert not torch.allclose(a.offsets, b.offsets, atol=1e-3)  # the measured arms are shorter


def test_measured_proportions_move_the_bones_and_the_root_not_the_pose(model, rec):
    """The capture with measured proportions: the refined rotations of the capture without them
    (the fit's bones are the same), its own bones, and the root the translation finds on them."""
    shipped = json.loads((resources.files("diffcap.assets") / "model" / "config.json").read_text())
    refine = RefineConfig(**shipped["capture"]["refine"])  # with the limb fit, as shipped
    for mode in ("sequence", "stream"):
        plain, measured = (Pipeline(model, CaptureConfig(mode=mode, body_proportions=p),
                                    refine_defaults=refine).capture(rec) for p in (False, True))
        assert measured.body.proportion_frames > 0
        assert torch.equal(measured.local_rot, plain.local_rot), mode
        assert torch.equal(measured.body.fit_offsets, plain.offsets), mode
        assert not torch.allclose(measured.offsets, plain.offsets, atol=1e-3), mode
        assert not torch.allclose(measured.trans, plain.trans, atol=1e-3), mode  # the root walks on them


def test_a_keypoint_beyond_any_image_does_not_poison_the_proportions():
    """A finite but absurd keypoint (1e200 px) overflows its frame's equations: that frame is left
    out, and the stream's later estimates stay finite."""
    joints_root, root, kp, cam = proportions_case(torch.ones(24), frames=120)
    bad = kp.copy()
    bad[::7, 15, 0] = 1e200
    est = BodyEstimator(cam.K, cam.R, cam.t, BodyEstimateConfig(proportions=True))
    with np.errstate(all="ignore"):
        est.update(joints_root[:60], root[:60], bad[:60])
    est.update(joints_root[60:], root[60:], kp[60:])
    e = est.estimate()
    assert torch.isfinite(e.offsets).all() and 60 < e.proportion_frames < 120


@pytest.fixture(scope="module")
def rec():
    return synthesize_recording(procedural_walk(seconds=150 / 60, seed=3), "clean", seed=4)


def stripped(rec):
    """The Recording with no ground truth and no skeleton, as a real one arrives."""
    return rec.without_truth()


@pytest.mark.parametrize("mode, proportions", [("sequence", False), ("stream", False), ("sequence", True),
                                              ("stream", True)])
def test_estimate_reads_neither_ground_truth_nor_the_recorded_skeleton(model, rec, mode, proportions):
    pipe = Pipeline(model, CaptureConfig(mode=mode, body_proportions=proportions))  # body: estimate
    assert pipe.config.body == "estimate" and pipe.applied()["body_proportions"] is proportions
    full, bare = pipe.capture(rec), pipe.capture(stripped(rec))
    for k in ("local_rot", "joints", "trans", "jdm_joints", "offsets"):
        assert torch.equal(getattr(full, k), getattr(bare, k)), k
    assert body_summary(full.body) == body_summary(bare.body) and full.body.frames == rec.num_frames
    assert (full.body.proportion_frames > 0) is proportions  # the setting reached the estimator
    # ... and it is not the recorded skeleton either.
    assert not torch.allclose(full.offsets, torch.from_numpy(rec.rest_offsets), atol=1e-3)
    recorded = Pipeline(model, CaptureConfig(mode=mode, body="recording")).capture(rec)
    assert torch.equal(recorded.offsets, torch.from_numpy(rec.rest_offsets).float())


def test_the_stream_estimates_causally(model, rec):
    """Poses a stream has emitted do not change when later frames differ: the estimate they
    were built on saw only the frames before them."""
    pipe = Pipeline(model, CaptureConfig(mode="stream"))

    def emitted(r, frames):
        eng = pipe.stream(r.K, r.cam_R, r.cam_t, r.fps)
        outs = [eng.push(r.imu_ori[t], r.imu_acc[t], r.imu_valid[t], r.kp2d[t]) for t in range(frames)]
        return torch.cat([o.joints for o in outs if o is not None]), eng

    cut = 110
    other = replace(rec, imu_acc=rec.imu_acc.copy(), kp2d=rec.kp2d.copy())
    other.imu_acc[cut:] += 3.0  # the future differs
    other.kp2d[cut:, :, :2] += 40.0
    a, eng_a = emitted(rec, rec.num_frames)
    b, eng_b = emitted(other, rec.num_frames)
    before = emitted(rec, cut)[0].shape[0]  # the poses emitted before frame `cut`
    assert before > 0 and torch.equal(a[:before], b[:before])
    assert not torch.equal(eng_a.offsets, eng_b.offsets)  # later windows did update it
    assert eng_a.body_estimate.frames <= rec.num_frames

