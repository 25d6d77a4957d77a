"""A Recording captured by the streaming engine and offline with the same settings (shared by the
tests that check a capture option gives the stream what it gives offline capture)."""

from __future__ import annotations

import torch

from diffcap.inference.pipeline import CaptureConfig, Pipeline


def streamed_and_offline(model, rec, **settings):
    """(stream's local rotations, stream's joints, offline capture) of ``rec`` under ``settings``
    (CaptureConfig fields; offline runs mode "window", which the stream reproduces), frame by frame
    through ``StreamingEngine.push`` and a final flush."""
    offline = Pipeline(model, CaptureConfig(mode="window", **settings)).capture(rec)
    eng = Pipeline(model, CaptureConfig(mode="stream", **settings)).stream(
        rec.K, rec.cam_R, rec.cam_t, rec.fps, rest_offsets=rec.rest_offsets)
    outs = [eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
            for t in range(rec.num_frames)]
    outs = [o for o in [*outs, eng.flush()] if o is not None]
    return torch.cat([o.local_rot for o in outs]), torch.cat([o.joints for o in outs]), offline
