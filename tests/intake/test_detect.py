"""``diffcap detect`` with the real MediaPipe Pose detector on a real photograph of a person
(matplotlib's sample image of Grace Hopper, shipped inside every matplotlib install)."""

from __future__ import annotations

import numpy as np
import pytest

from diffcap.errors import InputError

mp = pytest.importorskip("mediapipe", reason='the video extra: pip install -e ".[video]"')
cv2 = pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """8 frames of the portrait drifting sideways, then 4 black frames (nobody in view)."""
    import matplotlib.cbook as cbook
    from PIL import Image

    img = np.asarray(Image.open(cbook.get_sample_data("grace_hopper.jpg")).convert("RGB"))
    h, w = img.shape[:2]
    path = tmp_path_factory.mktemp("video") / "hopper.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (w, h))
    for i in range(8):
        vw.write(cv2.cvtColor(np.roll(img, 3 * i, axis=1), cv2.COLOR_RGB2BGR))
    for _ in range(4):
        vw.write(np.zeros((h, w, 3), np.uint8))
    vw.release()
    return path, (w, h)


def test_detect_cli_finds_the_person_in_pixels_and_nobody_in_black_frames(video, tmp_path, capsys):
    from diffcap.cli import main
    from diffcap.intake.detect import KeypointTrack

    path, (w, h) = video
    out = tmp_path / "kp.npz"
    assert main(["detect", "--video", str(path), "--out", str(out)]) == 0
    assert "person found in 66.7 %" in capsys.readouterr().out
    tr = KeypointTrack.load(out)
    assert tr.kp2d.shape == (12, 33, 3) and tr.image_size == (w, h) and tr.fps == pytest.approx(30)
    assert np.allclose(np.diff(tr.timestamps), 1 / 30, atol=1e-3)
    conf = tr.kp2d[..., 2]
    nose, l_sh, r_sh = tr.kp2d[:8, 0], tr.kp2d[:8, 11], tr.kp2d[:8, 12]
    assert (nose[:, 2] > 0.9).all() and (l_sh[:, 2] > 0.9).all() and (r_sh[:, 2] > 0.9).all()
    # Pixels, x right / y down: the face is in the upper half, the shoulders below it, and the
    # subject's LEFT shoulder is on the image's RIGHT (she faces the camera).
    assert (0.3 * w < nose[:, 0]).all() and (nose[:, 0] < 0.8 * w).all() and (nose[:, 1] < 0.5 * h).all()
    assert (l_sh[:, 1] > nose[:, 1]).all() and (l_sh[:, 0] > r_sh[:, 0] + 0.2 * w).all()
    # The image drifts right by 3 px a frame: so does the nose.
    assert np.polyfit(np.arange(8), nose[:, 0], 1)[0] == pytest.approx(3.0, abs=1.5)
    assert (conf[8:] == 0).all()  # a missed detection has confidence 0
    assert np.allclose(tr.K[0, 0], 623.8 / 640 * w) and np.allclose(tr.K[:2, 2], [w / 2, h / 2])


def test_detect_names_a_missing_or_broken_video(tmp_path):
    from diffcap.intake.detect import KeypointTrack, detect_video

    with pytest.raises(InputError, match="cannot open video"):
        detect_video(tmp_path / "none.mp4")
    bad = tmp_path / "broken.avi"
    bad.write_bytes(b"not a video at all" * 100)
    with pytest.raises(InputError, match="broken.avi"):
        detect_video(bad)
    with pytest.raises(InputError, match="not a diffcap-keypoints"):
        np.savez(tmp_path / "other.npz", x=np.zeros(3))
        KeypointTrack.load(tmp_path / "other.npz")
