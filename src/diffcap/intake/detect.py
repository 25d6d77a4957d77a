"""2D keypoints from video with the real MediaPipe Pose detector (``pip install -e ".[video]"``).

RobustCap's settings (DiffCap, Pan, Yi et al., Sec. 4.1, uses its detector): ``mp.solutions.pose``,
all 33 landmarks, ``model_complexity=1``, ``min_detection_confidence=0.0``,
``min_tracking_confidence=0.5``; a frame with no detection gets confidence 0 everywhere.
MediaPipe 0.10.21 carries its Pose models inside the wheel, so nothing is downloaded (its 1.x
releases need a separate model file and are not supported).

Output keypoints are in IMAGE PIXELS of the frame as decoded (x right, y down) with MediaPipe's
per-landmark visibility as the confidence: the ``kp2d`` convention of the Recording.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float

from diffcap.atomic import save_npz_atomic
from diffcap.errors import InputError
from diffcap.indices import NUM_KPTS

#: Focal length / image width of a typical webcam (RobustCap's live demo: 623.8 px at 640 px wide).
DEFAULT_FOCAL_PER_WIDTH = 623.8 / 640.0
KEYPOINTS_FORMAT = "diffcap-keypoints"
KEYPOINTS_VERSION = 1


def _mediapipe():
    try:
        import mediapipe as mp
    except ImportError:
        raise RuntimeError('diffcap detect needs MediaPipe 0.10.21: pip install -e ".[video]"') from None
    if not hasattr(mp, "solutions"):
        raise RuntimeError(
            f"MediaPipe {getattr(mp, '__version__', '?')} has no mp.solutions.pose; "
            'install 0.10.21: pip install -e ".[video]"'
        )
    return mp


def default_intrinsics(width: int, height: int) -> Float[np.ndarray, "3 3"]:
    """A webcam-like guess (pixels) for when the camera is not calibrated: fx = fy = 0.975·width,
    principal point at the image centre. Calibrate (OpenCV's chessboard) for real work."""
    f = DEFAULT_FOCAL_PER_WIDTH * width
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=np.float32)


class PoseDetector:
    """MediaPipe Pose on a stream of frames (tracking between frames, as live)."""

    def __init__(self, model_complexity: int = 1):
        mp = _mediapipe()
        self._pose = mp.solutions.pose.Pose(
            static_image_mode=False,
            model_complexity=model_complexity,
            min_detection_confidence=0.0,
            min_tracking_confidence=0.5,
        )

    def __call__(self, rgb: np.ndarray) -> Float[np.ndarray, "33 3"]:
        """One RGB uint8 frame (H, W, 3) -> (33, 3) x, y in pixels and confidence in [0, 1]."""
        h, w = rgb.shape[:2]
        res = self._pose.process(rgb)
        out = np.zeros((NUM_KPTS, 3), dtype=np.float32)
        if res.pose_landmarks is not None:
            lm = res.pose_landmarks.landmark
            out[:, 0] = [p.x * w for p in lm]
            out[:, 1] = [p.y * h for p in lm]
            out[:, 2] = np.clip([p.visibility for p in lm], 0.0, 1.0)
        return out

    def close(self) -> None:
        self._pose.close()

    def __enter__(self) -> PoseDetector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class KeypointTrack:
    """Keypoints of a video: ``kp2d`` (N, 33, 3) pixels + confidence, ``timestamps`` (N,) seconds
    of the video clock, the image size (width, height) and intrinsics ``K`` (pixels)."""

    kp2d: Float[np.ndarray, "frames 33 3"]
    timestamps: Float[np.ndarray, " frames"]
    image_size: tuple[int, int]
    K: Float[np.ndarray, "3 3"]
    fps: float
    source: str = ""

    def summary(self) -> str:
        """Frames, rate, size and how often a person was found, for a person to read."""
        conf = self.kp2d[..., 2]
        found = float((conf.max(1) > 0).mean() * 100)
        w, h = self.image_size
        return (f"{len(conf)} frames at {self.fps:g} fps, {w}x{h}, person found in {found:.1f} % of "
                f"frames, mean confidence {float(conf.mean()):.2f}")

    def save(self, path: str | Path) -> Path:
        return save_npz_atomic(path, {
            "format": np.array(KEYPOINTS_FORMAT), "version": np.array(KEYPOINTS_VERSION),
            "kp2d": self.kp2d.astype(np.float32), "timestamps": self.timestamps.astype(np.float64),
            "image_size": np.array(self.image_size, np.int32), "K": self.K.astype(np.float32),
            "fps": np.array(self.fps), "source": np.array(self.source)})

    @staticmethod
    def load(path: str | Path) -> KeypointTrack:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z.get("format", "")) != KEYPOINTS_FORMAT:
                    raise InputError(path, f"not a {KEYPOINTS_FORMAT} file (written by diffcap detect)")
                kp = z["kp2d"]
                if kp.ndim != 3 or kp.shape[1:] != (NUM_KPTS, 3):
                    raise InputError(path, f"kp2d: expected (N, 33, 3), got {kp.shape}")
                t = z["timestamps"]
                if t.shape != (len(kp),) or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
                    raise InputError(path, "timestamps: expected N increasing finite seconds")
                return KeypointTrack(
                    kp2d=kp,
                    timestamps=t,
                    image_size=tuple(int(v) for v in z["image_size"]),
                    K=z["K"],
                    fps=float(z["fps"]),
                    source=str(z["source"]),
                )
        except (OSError, ValueError, KeyError) as e:
            raise InputError(path, f"cannot read keypoints ({type(e).__name__}: {e})") from None


def open_video(source: str | int):
    """cv2.VideoCapture of a file path or a camera index, with a clear error if it fails."""
    import cv2

    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        what = f"camera {source}" if isinstance(source, int) else str(source)
        raise InputError(what, "cannot open video (missing file, unknown codec or no such camera)")
    return cap


def frames(cap, max_frames: int | None = None, wall_clock: bool = False
           ) -> Iterator[tuple[float, np.ndarray]]:
    """(timestamp seconds, RGB frame) from a cv2.VideoCapture. A file's timestamps come from the
    container (frame index / fps when it has none); with ``wall_clock`` (cameras) each frame is
    stamped with ``time.time()`` when it is read, the clock ``diffcap record-imu`` stamps with."""
    import cv2

    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    n = 0
    while max_frames is None or n < max_frames:
        ok, bgr = cap.read()
        if not ok:
            return
        if wall_clock:
            t = time.time()
        else:
            ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            t = ms / 1000.0 if ms and ms > 0 else n / fps
        n += 1
        yield t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def detect_video(
    path: str | Path | int, K: np.ndarray | None = None, max_frames: int | None = None, progress: bool = True
) -> KeypointTrack:
    """Run the detector over a whole video file, or a camera (an int) until ``max_frames`` or
    Ctrl-C; camera frames are stamped with the wall clock (see :func:`frames`)."""
    import cv2
    from tqdm import tqdm

    camera = isinstance(path, int)
    cap = open_video(path if camera else str(path))
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 30.0)
        total = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0) or None  # cameras report -1
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        kps, ts = [], []
        with PoseDetector() as det:
            stream = tqdm(frames(cap, max_frames, wall_clock=camera), total=total, desc="detect",
                          disable=not progress, unit="frame")
            try:
                for t, rgb in stream:
                    if ts and t <= ts[-1]:
                        t = ts[-1] + 1.0 / fps  # some containers repeat a timestamp
                    kps.append(det(rgb))
                    ts.append(t)
            except KeyboardInterrupt:
                if not camera:
                    raise  # a camera is stopped with Ctrl-C; what was seen is kept
    finally:
        cap.release()
    if not kps:
        raise InputError(path, "the video has no readable frame")
    return KeypointTrack(
        kp2d=np.stack(kps),
        timestamps=np.array(ts),
        image_size=(w, h),
        K=default_intrinsics(w, h) if K is None else np.asarray(K, np.float32),
        fps=fps,
        source=str(path),
    )


def parse_intrinsics(spec: str) -> np.ndarray:
    """``fx,fy,cx,cy`` (pixels) -> K."""
    try:
        fx, fy, cx, cy = (float(v) for v in spec.split(","))
    except ValueError:
        raise InputError("--intrinsics", f"expected fx,fy,cx,cy in pixels, got {spec!r}") from None
    if min(fx, fy) <= 0:
        raise InputError("--intrinsics", "focal lengths must be positive")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)


@dataclass(frozen=True)
class DetectConfig:
    """``diffcap detect``: the keypoints of a video file or a webcam, saved as a KeypointTrack."""

    out: str
    """Output keypoints .npz (diffcap-keypoints)."""
    video: str | None = None
    """A video file (or --camera)."""
    camera: int | None = None
    """A camera index (0 = the first webcam), stamped with the wall clock; stop with Ctrl-C."""
    intrinsics: str | None = None
    """fx,fy,cx,cy in pixels (default: a webcam-like guess)."""
    max_frames: int | None = None
    """Stop after this many frames."""

    def __post_init__(self) -> None:
        if (self.video is None) == (self.camera is None):
            raise ValueError("give one of --video and --camera")


def detect_to_file(cfg: DetectConfig) -> KeypointTrack:
    """Detect the keypoints ``cfg`` asks for and write them to ``cfg.out`` (and say so)."""
    K = parse_intrinsics(cfg.intrinsics) if cfg.intrinsics else None
    track = detect_video(cfg.video if cfg.video is not None else cfg.camera, K=K, max_frames=cfg.max_frames)
    track.save(cfg.out)
    print(f"wrote {cfg.out}: {track.summary()}")
    return track
