from pathlib import Path

import numpy as np
import pytest
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.inference.sliding import cross_fade, window_ends
from diffcap.inference.smoothing import SMOOTH_FRAMES
from diffcap.models.two_stage import TwoStageModel


def capture(model, rec, method="diffcap", **settings):
    """Offline capture through the one pipeline (``settings``: :class:`CaptureConfig` fields; on
    the Recording's skeleton unless told, as :func:`engine`: stream and offline on the same bones.
    The estimated body, which the stream builds causally, is tested in test_body_estimate.py)."""
    settings.setdefault("body", "recording")
    return Pipeline(model, CaptureConfig(method=method, **settings)).capture(rec)


def engine(model, rec, **settings):
    """The streaming engine of ``rec``'s camera and skeleton (``settings``: CaptureConfig fields)."""
    settings.setdefault("body", "recording")
    pipe = Pipeline(model, CaptureConfig(mode="stream", **settings))
    return pipe.stream(rec.K, rec.cam_R, rec.cam_t, rec.fps, rest_offsets=rec.rest_offsets)


def stream(model, rec, stride):
    eng = engine(model, rec, stride=stride)
    outs, when = [], []
    for t in range(rec.num_frames):
        out = eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
        if out is not None:
            outs.append(out)
            when.append((t, out.first_frame, out.local_rot.shape[0]))
    out = eng.flush()
    if out is not None:
        outs.append(out)
    return outs, when, eng


@pytest.mark.parametrize("frames, stride", [(157, 10), (150, 30), (45, 10)])
def test_stream_equals_offline_window_mode(model, frames, stride):
    rec = synthesize_recording(procedural_walk(seconds=frames / 60, seed=1), "occluded", seed=2)
    outs, when, eng = stream(model, rec, stride)
    local = torch.cat([o.local_rot for o in outs])
    assert local.shape[0] == rec.num_frames
    off = capture(model, rec, stride=stride, mode="window")
    assert torch.allclose(local, off.local_rot, atol=1e-4)
    joints = torch.cat([o.joints for o in outs])
    assert (joints - off.joints).norm(dim=-1).max() < 1e-4  # metres
    # After the first window (start-up: nothing before 60 frames), every frame leaves at most
    # 2*stride - 1 frames after it arrived.
    for t, first, _k in when[1:]:
        assert t - first <= eng.latency_frames


@pytest.mark.parametrize("adapt", [0.0, 0.6])  # 0.6: each frame's kernel from its residuals
def test_stream_refines_on_the_keypoints_as_offline_capture_does(model, adapt):

    from diffcap.inference.refine import RefineConfig

    refined = TwoStageModel(model.config)
    refined.load_state_dict(model.state_dict())
    cfg = RefineConfig(iters=5, kernel_adapt=adapt, kernel_max_m=0.08, kernel_agree_deg=15.0 * (adapt > 0))
    refined.capture_defaults = {"refine": cfg.to_dict()}  # as a checkpoint has them
    refined.eval()
    # Jittery keypoints: the refinement's jitter gate then depends on the keypoints of frames
    # before each emitted block, which the stream must hand over as offline capture sees them.
    rec = synthesize_recording(procedural_walk(seconds=100 / 60, seed=1), "noisy:0.005", seed=2)
    outs, _, _ = stream(refined, rec, 10)
    local = torch.cat([o.local_rot for o in outs])
    off = capture(refined, rec, stride=10, mode="window")
    assert torch.allclose(local, off.local_rot, atol=1e-4)
    plain = capture(model, rec, stride=10, mode="window")
    assert (off.local_rot - plain.local_rot).abs().max() > 1e-3  # the refinement did act
    off_plain = capture(refined, rec, stride=10, mode="window", refine=False)
    assert torch.equal(off_plain.local_rot, plain.local_rot)
    # Without the camera nothing is refined.
    nocam = capture(refined, rec, "diffcap-no-camera", stride=10, mode="window")
    nocam_plain = capture(model, rec, "diffcap-no-camera", stride=10, mode="window")
    assert torch.equal(nocam.local_rot, nocam_plain.local_rot)


def test_latency_of_stride_10_is_the_papers_0_32_s_plus_the_smoothing(model):
    eng = Pipeline(model, CaptureConfig(mode="stream", smooth=0)).stream(np.eye(3), np.eye(3))
    assert eng.latency_frames == 19 and abs(eng.latency_frames / 60 - 0.32) < 0.01
    eng = Pipeline(model, CaptureConfig(mode="stream")).stream(np.eye(3), np.eye(3))  # serve's default
    assert eng.latency_frames == 19 + SMOOTH_FRAMES == 21  # 0.35 s


def test_memory_is_bounded(model):
    rec = synthesize_recording(procedural_walk(seconds=3, seed=0), "clean", seed=0)
    eng = engine(model, rec, stride=30)
    for _ in range(3):
        for t in range(rec.num_frames):
            eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
    assert len(eng.imu) == eng.window and len(eng.root) == eng.window
    assert eng.f_joints.pending.shape[0] == 30
    assert eng.smoother.q.shape[0] == 2 * SMOOTH_FRAMES  # context + the poses held back


def test_cross_fade_weights_and_coverage():
    n, stride = 150, 30
    ends = window_ends(n, 60, stride)
    assert ends == [60, 90, 120, 150]
    # Window k predicts the constant k: the overlap ramps from the old to the new value.
    w = torch.stack([torch.full((60, 1), float(k)) for k in range(len(ends))])
    out = cross_fade(w, ends, n, stride)[:, 0]
    assert torch.all(out[:30] == 0)
    assert torch.allclose(out[30:60], torch.arange(1, 31) / 30)
    assert out[59] == 1.0 and torch.allclose(out[60:90], 1 + torch.arange(1, 31) / 30)


def test_fast_path_matches_eager_stream(model):
    pytest.importorskip("onnxruntime")
    rec = synthesize_recording(procedural_walk(seconds=1.5, seed=3), "clean", seed=1)
    outs = {}
    for path in ("eager", "fast"):
        eng = engine(model, rec, stride=10, path=path)
        caps = [eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
                for t in range(rec.num_frames)] + [eng.flush()]
        outs[path] = torch.cat([c.joints for c in caps if c is not None])
    assert outs["fast"].shape == outs["eager"].shape
    assert (outs["fast"] - outs["eager"]).norm(dim=-1).max() < 1e-3  # metres: <= 1 mm


def test_fast_int8_path_stays_close_to_the_eager_stream(model):
    """ONNX Runtime's own int8 graph (``--path fast-int8``), built in a temporary folder when the
    engine starts. Measured on this tiny untrained model (stream of 1.5 s, stride 10): JDM joints
    at most 2.7 cm from eager, the pose (joints about the root) 4.4 mm median, 7.6 mm mean; single
    joints of the untrained PDM's near-degenerate 6D rotations can flip (0.5 m at worst), so the
    pose is bounded by its median and mean, the JDM joints by their maximum (bounds ~2x)."""
    pytest.importorskip("onnxruntime.quantization")
    pytest.importorskip("onnx")
    import diffcap

    rec = synthesize_recording(procedural_walk(seconds=1.5, seed=3), "clean", seed=1)
    outs, jdm = {}, {}
    for path in ("eager", "fast-int8"):
        eng = engine(model, rec, stride=10, path=path)
        if path == "fast-int8":
            assert eng.fast.int8 and eng.fast.path.name == "int8.onnx"
            assert Path(diffcap.__file__).parent not in eng.fast.path.parents  # nothing in the package
        caps = [eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
                for t in range(rec.num_frames)] + [eng.flush()]
        caps = [c for c in caps if c is not None]
        joints = torch.cat([c.joints for c in caps])
        outs[path], jdm[path] = joints - joints[:, :1], torch.cat([c.jdm_joints for c in caps])
    assert outs["fast-int8"].shape == outs["eager"].shape
    assert 0 < float((jdm["fast-int8"] - jdm["eager"]).norm(dim=-1).max()) < 0.05  # metres
    pose = (outs["fast-int8"] - outs["eager"]).norm(dim=-1)
    assert float(pose.median()) < 0.01 and float(pose.mean()) < 0.015  # metres


def test_bf16_path_runs_and_stays_close_to_the_fp32_reference(model):
    """bf16 autocast: same windows, same noise; only the matrix products lose precision."""
    rec = synthesize_recording(procedural_walk(seconds=1.5, seed=1), "clean", seed=2)
    outs = {}
    for path in ("eager", "bf16"):
        eng = engine(model, rec, stride=10, path=path)
        caps = [c for t in range(rec.num_frames)
                if (c := eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])) is not None]
        caps.append(eng.flush())
        joints = torch.cat([c.joints for c in caps if c is not None])
        outs[path] = joints - joints[:, :1]  # the pose; the root path is another stage
    assert outs["bf16"].dtype == torch.float32 and outs["bf16"].shape == outs["eager"].shape
    diff = (outs["bf16"] - outs["eager"]).norm(dim=-1)
    assert 0 < float(diff.mean()) < 0.02  # metres: different arithmetic, not a different answer
    with pytest.raises(ValueError, match="path must be one of"):
        CaptureConfig(mode="stream", path="int3")


@pytest.mark.parametrize("sampling", [{}, {"jdm_ddim_steps": 2, "guided_steps": 1},
                                      {"num_steps": 2, "spacing": "trailing", "jdm_spacing": "official",
                                       "guided_steps": 1}])
def test_fast_path_applies_guidance_like_the_eager_path(model, sampling):
    """Also with the JDM's own steps and guidance on its first step only (the graph unrolls
    the JDM's 2 steps, the first on the doubled batch, then the PDM's 5), and with each model's
    own timestep spacing (the PDM's 2 trailing steps at t = 999, 499)."""
    pytest.importorskip("onnxruntime")
    from dataclasses import replace

    guided = TwoStageModel(model.config).eval()
    guided.load_state_dict(model.state_dict())
    guided.config = replace(model.config, sampler=replace(model.config.sampler, guidance=3.0, **sampling))
    rec = synthesize_recording(procedural_walk(seconds=1.5, seed=3), "clean", seed=1)
    outs = {}
    for name, m, path in (("eager", guided, "eager"), ("fast", guided, "fast"), ("w1", model, "eager")):
        eng = engine(m, rec, stride=10, path=path)
        caps = [eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
                for t in range(rec.num_frames)] + [eng.flush()]
        outs[name] = torch.cat([c.joints for c in caps if c is not None])
    assert (outs["fast"] - outs["eager"]).norm(dim=-1).max() < 1e-3  # metres
    assert (outs["eager"] - outs["w1"]).norm(dim=-1).max() > 1e-3  # guidance did change the pose


def test_streams_of_one_pipeline_share_its_onnx_graph(model):
    """The fast path's window graph is exported once per pipeline, not per live source: a
    second source's engine (a server's next connection) reuses it; an IMU-only source gets the
    unguided graph, also built once."""
    pytest.importorskip("onnxruntime")
    pipe = Pipeline(model, CaptureConfig(mode="stream", path="fast"))
    a, b = pipe.stream(np.eye(3), np.eye(3)), pipe.stream(np.eye(3), np.eye(3))
    assert a.fast is not None and a.fast is b.fast
    c, d = (pipe.stream(np.eye(3), np.eye(3), use_camera=False) for _ in range(2))
    assert c.fast is d.fast and c.fast is not a.fast


def test_a_pelvis_dropout_across_a_window_boundary_holds_the_last_orientation(model):
    """Frames are featurised per window: a dropout that starts in one window's frames and goes
    on in the next holds the orientation of the last valid frame before it."""
    rec = synthesize_recording(procedural_walk(seconds=2.0, seed=3), "clean", seed=1)
    valid = rec.imu_valid.copy()
    valid[65:78, 5] = False  # the pelvis sensor (index 5), frames 65-77; windows end at 60, 70, 80
    eng = engine(model, rec)
    for t in range(80):
        eng.push(rec.imu_ori[t], rec.imu_acc[t], valid[t], rec.kp2d[t])
    roots = torch.stack(list(eng.root))  # frames 20-79
    held = torch.as_tensor(rec.imu_ori[64, 5]).float()
    assert torch.equal(roots[65 - 20 : 78 - 20], held.expand(13, 3, 3))
    assert torch.equal(roots[78 - 20], torch.as_tensor(rec.imu_ori[78, 5]).float())


def test_stream_gates_the_kernel_on_the_windows_disagreement_as_offline_does(model):
    """``refine.unsure_mm``: frames whose running median of the JDM windows' disagreement is
    above it are fitted with the Cauchy kernel, the others with Geman-McClure, and a stream
    (which measures the disagreement window by window) does exactly what offline capture does."""
    from dataclasses import replace

    from diffcap.inference.refine import RefineConfig
    from diffcap.inference.sliding import causal_median

    rec = synthesize_recording(procedural_walk(seconds=157 / 60, seed=1), "noisy:0.005", seed=2)
    base_cfg = RefineConfig(iters=5, kernel_adapt=0.6, kernel_max_m=0.08)

    def with_refine(cfg):
        m = TwoStageModel(model.config)
        m.load_state_dict(model.state_dict())
        m.capture_defaults = {"refine": cfg.to_dict()}
        return m.eval()

    flat = {"stride": 10, "mode": "window", "smooth": 0}  # each frame its own (no output smoothing)
    base = capture(with_refine(base_cfg), rec, **flat)
    apart = base.disagreement_mm.numpy()
    assert apart.shape == (rec.num_frames,)
    assert np.isnan(apart[:40]).all() and np.isfinite(apart[50:-10]).all()  # blended frames only
    doubt = causal_median(apart, 30)
    # A threshold in the widest gap between the middle half's values, so that the stream's
    # float-level differences from offline capture cannot move a frame across it.
    v = np.unique(doubt[np.isfinite(doubt)])
    mid = v[len(v) // 4 : 3 * len(v) // 4 + 1]
    i = int(np.argmax(np.diff(mid)))
    tau = float(mid[i] + mid[i + 1]) / 2
    gated_cfg = replace(base_cfg, unsure_mm=tau, unsure_frames=30)
    gated_model = with_refine(gated_cfg)
    gated = capture(gated_model, rec, **flat)
    cauchy = capture(with_refine(replace(base_cfg, kernel_shape="cauchy")), rec, **flat)
    unsure = np.nan_to_num(doubt, nan=-1.0) > tau
    assert 10 < unsure.sum() < rec.num_frames - 10
    torch.testing.assert_close(gated.local_rot[~unsure], base.local_rot[~unsure], atol=1e-5, rtol=0)
    torch.testing.assert_close(gated.local_rot[unsure], cauchy.local_rot[unsure], atol=1e-5, rtol=0)
    assert (cauchy.local_rot[unsure] - base.local_rot[unsure]).abs().max() > 1e-4  # the kernels differ
    # As shipped: the output smoothed, and the camera checked against the IMUs (kernel_agree_deg).
    for m in (gated_model, with_refine(replace(gated_cfg, kernel_agree_deg=15.0))):
        outs, _, _ = stream(m, rec, 10)
        smoothed = capture(m, rec, stride=10, mode="window")
        streamed = torch.cat([o.local_rot for o in outs])
        torch.testing.assert_close(streamed, smoothed.local_rot, atol=1e-4, rtol=0)
        apart = torch.cat([o.disagreement_mm for o in outs])  # the stream reports it frame by frame too
        torch.testing.assert_close(apart, smoothed.disagreement_mm, atol=1e-3, rtol=0, equal_nan=True)
