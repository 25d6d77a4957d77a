"""``diffcap capture --view``: a capture in the Rerun viewer, or saved as a Rerun recording (.rrd).

Needs the ``view`` extra (``pip install 'diffcap[view]'``: ``rerun-sdk``). A saved ``.rrd`` opens
later, offline, with ``rerun FILE.rrd`` (the viewer ships inside the package); writing one needs
no display. What is logged, on two timelines (``frame``: the frame index; ``time``: seconds at
the capture's fps):

======================================  =========================================================
entity                                  what
======================================  =========================================================
``world``                               the world frame: right-handed, Y up, metres (the viewer
                                        is told so; the subject's T-pose faces +Z)
``world/capture/bones``, ``…/joints``   the captured SMPL-24 skeleton: one line strip per bone,
                                        one point per joint (named), world positions
``world/capture/root_path``             the captured pelvis trajectory, the whole take (static)
``world/truth/…``                       the same for the Recording's ground truth, when it has one
``world/camera``                        the camera: world -> camera extrinsics and its pinhole
                                        (``K``, image size, OpenCV axes: x right, y down, z forward)
``world/camera/keypoints``              the frame's 2D keypoints (MediaPipe 33 with confidence > 0,
                                        drawn with MediaPipe's pose connections)
``world/imu/<sensor>``                  each sensor's axes (x red, y green, z blue, 12 cm) on its
                                        bone of the captured skeleton, turned as the Recording's
                                        IMU orientation; cleared while the sensor is invalid
``metrics/joint_error_mm``              per frame: mean distance of the pelvis-relative joints,
                                        capture vs ground truth (when there is one)
``settings``                            the capture's settings (``meta``), as text (static)
======================================  =========================================================

The default layout puts the 3D scene beside the camera's image plane, where the keypoints are
drawn with both skeletons projected through the camera (a reprojection check at a glance), and
the error plot. Rerun's viewer collects anonymous usage data unless told not to (it says so
when first started): ``rerun analytics disable``. A spawned viewer listens for the SDK on port
9876.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from diffcap.errors import InputError
from diffcap.indices import IMU_JOINTS, IMU_NAMES, JOINT_NAMES, MEDIAPIPE_NAMES, PARENTS

INSTALL_HINT = "pip install 'diffcap[view]'"
#: MediaPipe Pose's landmark connections (``mp.solutions.pose.POSE_CONNECTIONS``).
POSE_CONNECTIONS: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 7), (0, 4), (4, 5), (5, 6), (6, 8), (9, 10), (11, 12), (11, 13),
    (13, 15), (15, 17), (15, 19), (15, 21), (17, 19), (12, 14), (14, 16), (16, 18), (16, 20),
    (16, 22), (18, 20), (11, 23), (12, 24), (23, 24), (23, 25), (24, 26), (25, 27), (26, 28),
    (27, 29), (28, 30), (29, 31), (30, 32), (27, 31), (28, 32),
)  # fmt: skip
#: Where each sensor's axes are drawn: the middle of its segment (joint -> this child joint:
#: forearms, lower legs), or the joint itself (head, pelvis).
SEGMENT_END = {18: 20, 19: 21, 4: 7, 5: 8}
AXIS_LENGTH_M = 0.12
CAPTURE_COLOR, TRUTH_COLOR, KEYPOINT_COLOR = (255, 140, 0), (120, 170, 255), (60, 220, 60)
KEYPOINTS_CLASS, CAPTURE_CLASS, TRUTH_CLASS = 0, 1, 2


class CaptureLike(Protocol):
    joints: Any  # (N, 24, 3) world metres (torch tensor or array)
    fps: float


class RecordingLike(Protocol):
    """What is read of a :class:`diffcap.data.recording.Recording`."""

    imu_ori: np.ndarray  # (N, 6, 3, 3) world bone orientation of each sensor's segment
    imu_valid: np.ndarray  # (N, 6)
    kp2d: np.ndarray  # (N, 33, 3) pixels + confidence
    K: np.ndarray
    image_size: np.ndarray
    cam_R: np.ndarray
    cam_t: np.ndarray
    gt_joints: np.ndarray | None
    gt_local_rot: np.ndarray | None
    gt_trans: np.ndarray | None
    rest_offsets: np.ndarray | None


def check_available() -> None:
    """InputError telling how to install the viewer when ``rerun-sdk`` is missing (cheap: no import)."""
    # rerun_bindings too: another PyPI package is also named "rerun".
    if importlib.util.find_spec("rerun") is None or importlib.util.find_spec("rerun_bindings") is None:
        raise InputError("--view", f"the viewer needs the rerun-sdk package: {INSTALL_HINT}")


def _rerun():
    check_available()
    try:
        import rerun
    except ImportError as e:  # installed but broken (e.g. against another numpy)
        raise InputError("--view", f"rerun-sdk does not import ({e}); reinstall it: {INSTALL_HINT}") from None
    return rerun


def has_display() -> bool:
    """Whether a spawned viewer window can open (on Linux: an X11 or Wayland display is set)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def truth_joints(rec: RecordingLike) -> np.ndarray | None:
    """(N, 24, 3) world ground-truth joints of ``rec``, or None when it has no ground truth."""
    if rec.gt_joints is not None:
        return np.asarray(rec.gt_joints, dtype=np.float32)
    if rec.gt_local_rot is None or rec.gt_trans is None or rec.rest_offsets is None:
        return None
    import torch

    from diffcap.body.skeleton import forward_kinematics

    local, offsets, trans = (torch.as_tensor(np.asarray(a, dtype=np.float32))
                             for a in (rec.gt_local_rot, rec.rest_offsets, rec.gt_trans))
    _, joints = forward_kinematics(local, offsets, trans)
    return joints.numpy()


def sensor_positions(joints: np.ndarray) -> np.ndarray:
    """(N, 6, 3): where each sensor's axes are drawn on the skeleton ``joints`` (N, 24, 3)."""
    ends = [SEGMENT_END.get(j, j) for j in IMU_JOINTS]
    return 0.5 * (joints[:, list(IMU_JOINTS)] + joints[:, ends])


def blueprint(camera: bool, truth: bool, image_size=None, center=None):
    """The default layout: the 3D scene (its eye 3.5 m from ``center``, the mean pelvis, looking
    at it); beside it the camera's image (``image_size`` pixels) with the keypoints and the
    skeletons projected into it, and the error plot."""
    import rerun.blueprint as rrb

    eye = None
    if center is not None:
        c = np.asarray(center, dtype=np.float32)
        eye = rrb.archetypes.EyeControls3D(position=c + np.float32([0.0, 1.0, 3.5]), look_target=c,
                                           eye_up=[0.0, 1.0, 0.0], tracking_entity="/world/capture/joints")
    scene = rrb.Spatial3DView(origin="/world", name="capture (3D, Y up)", eye_controls=eye)
    side = []
    if camera:
        bounds = None
        if image_size is not None:
            w, h = (float(v) for v in np.asarray(image_size).reshape(2))
            bounds = rrb.VisualBounds2D(x_range=[0.0, w], y_range=[0.0, h])
        side.append(rrb.Spatial2DView(origin="/world/camera", name="camera: keypoints + projected skeletons",
                                      contents=["$origin/**", "/world/capture/**", "/world/truth/**"],
                                      visual_bounds=bounds))
    if truth:
        side.append(rrb.TimeSeriesView(origin="/metrics", name="joint error (mm)"))
    layout = rrb.Horizontal(scene, rrb.Vertical(*side), column_shares=[3, 2]) if side else scene
    return rrb.Blueprint(layout, collapse_panels=True)


def log_capture(stream, cap: CaptureLike, rec: RecordingLike, *, camera: bool = True,
                meta: dict | None = None) -> None:
    """Log ``cap`` and the Recording ``rec`` it was captured from to the Rerun ``stream``
    (a ``rerun.RecordingStream``); ``camera`` False: a camera-less Recording (no camera,
    no keypoints)."""
    import rerun as rr

    joints = np.asarray(cap.joints, dtype=np.float32)
    n, fps = joints.shape[0], float(cap.fps)
    truth = truth_joints(rec)
    if truth is not None and truth.shape[0] != n:
        truth = None  # not frame-aligned with the capture: not shown
    stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
    smpl_names = [rr.AnnotationInfo(id=i, label=name) for i, name in enumerate(JOINT_NAMES)]
    mp_names = [rr.AnnotationInfo(id=i, label=name) for i, name in enumerate(MEDIAPIPE_NAMES)]

    def cls(i: int, label: str, color, names, connections=()):
        return rr.ClassDescription(info=rr.AnnotationInfo(id=i, label=label, color=color),
                                   keypoint_annotations=names, keypoint_connections=list(connections))

    stream.log("/", rr.AnnotationContext([
        cls(KEYPOINTS_CLASS, "mediapipe", KEYPOINT_COLOR, mp_names, POSE_CONNECTIONS),
        cls(CAPTURE_CLASS, "capture", CAPTURE_COLOR, smpl_names),
        cls(TRUTH_CLASS, "truth", TRUTH_COLOR, smpl_names),
    ]), static=True)
    if meta:
        stream.log("settings", rr.TextDocument(json.dumps(meta, indent=2, default=str)), static=True)
    skeletons = [("capture", joints, CAPTURE_COLOR, CAPTURE_CLASS)]
    if truth is not None:
        skeletons.append(("truth", truth, TRUTH_COLOR, TRUTH_CLASS))
    for name, j, color, _ in skeletons:
        stream.log(f"world/{name}/root_path", rr.LineStrips3D([j[:, 0]], colors=[color], radii=0.004),
                   static=True)
    if camera:
        w, h = (float(v) for v in np.asarray(rec.image_size).reshape(2))
        stream.log("world/camera", rr.Transform3D(translation=np.asarray(rec.cam_t, np.float32),
                                                  mat3x3=np.asarray(rec.cam_R, np.float32),
                                                  relation=rr.TransformRelation.ChildFromParent), static=True)
        stream.log("world/camera", rr.Pinhole(image_from_camera=np.asarray(rec.K, np.float32),
                                              resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF,
                                              image_plane_distance=0.5), static=True)
    bones = [j for j in range(len(PARENTS)) if PARENTS[j] >= 0]
    joint_ids = np.arange(len(PARENTS))
    parents = [PARENTS[j] for j in bones]
    sensors = sensor_positions(joints)
    ori = np.asarray(rec.imu_ori, dtype=np.float32)
    valid = np.asarray(rec.imu_valid, dtype=bool) & np.isfinite(ori).all(axis=(-2, -1))
    kp = np.asarray(rec.kp2d, dtype=np.float32)
    axis_colors = [(230, 40, 40), (40, 200, 40), (40, 90, 240)]
    for t in range(n):
        stream.set_time("frame", sequence=t)
        stream.set_time("time", duration=t / fps)
        for name, j, color, cls in skeletons:
            strips = np.stack([j[t, bones], j[t, parents]], axis=1)  # (23, 2, 3): child -> parent
            stream.log(f"world/{name}/bones", rr.LineStrips3D(strips, colors=[color], radii=0.01))
            points = rr.Points3D(j[t], radii=0.018, class_ids=cls, keypoint_ids=joint_ids, show_labels=False)
            stream.log(f"world/{name}/joints", points)
        for s, sensor in enumerate(IMU_NAMES):
            if t < ori.shape[0] and valid[t, s]:
                # Columns of the world orientation are the sensor segment's axes in the world.
                stream.log(f"world/imu/{sensor}", rr.Arrows3D(vectors=AXIS_LENGTH_M * ori[t, s].T,
                                                              origins=np.repeat(sensors[t, s][None], 3, 0),
                                                              colors=axis_colors, radii=0.005))
            else:
                stream.log(f"world/imu/{sensor}", rr.Clear(recursive=False))
        if camera and t < kp.shape[0]:
            seen = (kp[t, :, 2] > 0) & np.isfinite(kp[t]).all(axis=1)
            ids = np.flatnonzero(seen)
            stream.log("world/camera/keypoints", rr.Points2D(kp[t, ids, :2], class_ids=KEYPOINTS_CLASS,
                                                             keypoint_ids=ids, radii=3.0, show_labels=False))
        if truth is not None:
            err = np.linalg.norm((joints[t] - joints[t, :1]) - (truth[t] - truth[t, :1]), axis=-1).mean()
            stream.log("metrics/joint_error_mm", rr.Scalars(1000.0 * float(err)))


def show_capture(cap: CaptureLike, rec: RecordingLike, *, save: str | Path | None = None, spawn: bool = False,
                 camera: bool = True, meta: dict | None = None, name: str = "capture") -> Path | None:
    """Log a capture to a saved Rerun recording ``save`` (.rrd) and/or a spawned Rerun viewer
    (``spawn``: needs a display); returns the saved path. Without ``rerun-sdk``: InputError
    telling how to install it."""
    rr = _rerun()
    if save is None and not spawn:
        raise ValueError("give save= (a .rrd path) or spawn=True")
    stream = rr.RecordingStream("diffcap")
    truth = rec.gt_joints is not None or (rec.gt_local_rot is not None and rec.gt_trans is not None
                                          and rec.rest_offsets is not None)
    center = np.asarray(cap.joints, dtype=np.float32)[:, 0].mean(axis=0)
    bp = blueprint(camera, truth, rec.image_size if camera else None, center)
    sinks = []
    if spawn:
        rr.spawn(connect=False, default_blueprint=bp)
        sinks.append(rr.GrpcSink())
    if save is not None:
        save = Path(save)
        save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    stream.set_sinks(*sinks, default_blueprint=bp)
    stream.send_recording_name(name)
    log_capture(stream, cap, rec, camera=camera, meta=meta)
    stream.flush()
    stream.disconnect()  # closes the file (its footer) and the connection
    return save
