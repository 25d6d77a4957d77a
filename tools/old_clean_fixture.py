"""Write ``tests/fixtures/old_clean_3d4bc6c.npz``: what the ``clean`` condition produced before
the detector model (commit 3d4bc6c), which ``oracle`` must reproduce. Run it with that
commit's code on the path (a worktree), on this script's two cases:

    git worktree add /tmp/c3d 3d4bc6c
    PYTHONPATH=/tmp/c3d/src python tools/old_clean_fixture.py clean tests/fixtures/old_clean_3d4bc6c.npz

(``PYTHONPATH=src python tools/old_clean_fixture.py oracle OUT`` gives the current ``oracle``.)
Arrays: ``walk_*``, the Recording of ``procedural_walk(3.0, seed=1)`` at seed 2 (kp2d in pixels,
K, world -> camera cam_R and cam_t in metres); ``synthetic_kp``, the keypoints (pixels +
confidence) of ``tests/sensors/test_conditions.py``'s moving landmarks through its camera.
Equality is bit for bit on one CPU, but the bits differ between CPUs (torch's vectorised sin /
cos differ between AVX2 and AVX-512 builds), so the tests compare within 1e-3 px.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.sensors.camera import Camera, intrinsics, look_at_rotation
from diffcap.sensors.conditions import synthesize_keypoints

SIZE = (1920, 1080)


def synthetic_landmarks() -> torch.Tensor:
    """(240, 33, 3) world landmarks (metres) moving smoothly: the conditions test's case."""
    t = torch.arange(240, dtype=torch.float32)[:, None] / 60
    k = torch.arange(33, dtype=torch.float32)[None]
    return torch.stack([0.3 * torch.sin(0.7 * k + 2 * t) + 0.02 * k - 0.3, 0.05 * k * torch.cos(t),
                        0.1 * torch.cos(k + t)], -1)


def synthetic_camera() -> Camera:
    eye = torch.tensor([0.0, 1.0, 5.0])
    R = look_at_rotation(eye, torch.tensor([0.0, 0.5, 0.0]))
    return Camera(intrinsics(1300.0, *SIZE), R, -(R @ eye), *SIZE)


def main(condition: str, out: str) -> None:
    rec = synthesize_recording(procedural_walk(3.0, seed=1), condition, seed=2)
    gen = torch.Generator().manual_seed(7)
    kp = synthesize_keypoints(synthetic_landmarks(), synthetic_camera(), condition, gen)
    np.savez_compressed(out, walk_kp2d=rec.kp2d, walk_K=rec.K, walk_cam_R=rec.cam_R, walk_cam_t=rec.cam_t,
                        synthetic_kp=kp.numpy())
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
