"""The one capture pipeline: its config checked once, its settings decided once, and its two
calls (offline, stream) giving the same poses."""

import json
import re

import numpy as np
import pytest
import torch

from diffcap.atomic import save_npz_atomic
from diffcap.body.skeleton import Skeleton, forward_kinematics
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.errors import InputError
from diffcap.inference.body_estimate import NEUTRAL_STATURE_M, body_summary, stature_of
from diffcap.inference.pipeline import (
    DEFAULT_STRIDE,
    CaptureConfig,
    Pipeline,
    parse_body,
)
from diffcap.inference.refine import RefineConfig
from diffcap.inference.sliding import latency_frames
from diffcap.io.export import load_capture, write_capture
from diffcap.models.checkpoint import load_checkpoint, save_checkpoint
from diffcap.models.two_stage import TwoStageModel


@pytest.fixture(scope="module")
def rec():
    return synthesize_recording(procedural_walk(seconds=100 / 60, seed=1), "clean", seed=2)


@pytest.mark.parametrize("bad, match", [
    (dict(method="diffcap-2"), "method must be one of"),
    (dict(mode="live"), "mode must be one of"),
    (dict(path="fast"), "use mode 'stream'"),
    (dict(path="fast-int8"), "use mode 'stream'"),
    (dict(path="fast-int8", mode="window"), "fast-int8.*use mode 'stream'"),
    (dict(stride=0), "stride must be an integer >= 1"),
    (dict(steps=2.5), "steps must be an integer"),
    (dict(guidance=-1.0), "guidance"),
    (dict(body="tall"), "body must be"),
    (dict(body="height:7"), r"\[0.5, 2.5\]"),
    (dict(body="height:nan"), r"\[0.5, 2.5\]"),
    (dict(refine="yes"), "refine must be True or False"),
])
def test_config_is_checked_when_made(bad, match):
    with pytest.raises(ValueError, match=match):
        CaptureConfig(**bad)


def test_stride_is_resolved_once_per_mode_and_checked_against_the_window(model):
    assert Pipeline(model).config.stride == DEFAULT_STRIDE["sequence"] == 30
    assert Pipeline(model, CaptureConfig(mode="stream")).config.stride == DEFAULT_STRIDE["stream"] == 10
    assert latency_frames(10) == 19  # 0.32 s at 60 fps: the paper's live latency
    with pytest.raises(ValueError, match=r"stride must be in \[1, 30\]"):
        Pipeline(model, CaptureConfig(stride=31))


def test_body_options_pick_the_bones(model, rec):
    neutral = Skeleton.smpl_neutral().offsets
    own = torch.from_numpy(rec.rest_offsets)
    off, label = Pipeline(model).offsets(rec.rest_offsets)  # the default never reads them
    assert label == "estimate" and off is None
    recording = CaptureConfig(body="recording")
    off, label = Pipeline(model, recording).offsets(rec.rest_offsets)
    assert label == "recording" and torch.equal(off, own)
    off, label = Pipeline(model, recording).offsets(None)  # a Recording without a skeleton
    assert label == "neutral" and torch.equal(off, neutral)
    off, label = Pipeline(model, CaptureConfig(body="neutral")).offsets(rec.rest_offsets)
    assert label == "neutral" and torch.equal(off, neutral)
    off, label = Pipeline(model, CaptureConfig(body="height:1.87")).offsets(rec.rest_offsets)
    assert label == "height:1.87" and off is None  # estimated, at that stature: never the Recording's
    assert parse_body("height:1.6") == ("height", 1.6)
    # A measured stature: the estimate's proportions (the neutral body's no longer), its size
    # the one that gives the stature; a taller subject the same shape, larger (metres).
    for mode in ("sequence", "stream"):
        caps = {h: Pipeline(model, CaptureConfig(body=f"height:{h}", mode=mode)).capture(_stripped(rec))
                for h in (1.6, 2.0)}
        for h, cap in caps.items():
            assert cap.body is not None and cap.body.stature_m == pytest.approx(h, abs=1e-5), mode
        assert torch.allclose(caps[2.0].offsets, caps[1.6].offsets * (2.0 / 1.6), atol=1e-6), mode
        # never the Recording's skeleton or truth: the same capture with them left in
        full = Pipeline(model, CaptureConfig(body="height:1.6", mode=mode)).capture(rec)
        same = caps[1.6]
        assert torch.equal(full.offsets, same.offsets) and torch.equal(full.local_rot, same.local_rot), mode
        assert torch.equal(full.trans, same.trans), mode


def _save_take(cap, path):
    """``cap`` written as ``diffcap capture`` writes it (its settings' meta abridged)."""
    meta = {"body_estimate": body_summary(cap.body)} if cap.body is not None else {}
    return write_capture(path, cap, meta, cap.offsets)


def test_a_body_file_is_the_earlier_captures_body(model, rec, tmp_path):
    """``--body file:CAPTURE.npz``: a calibration take's skeleton and refinement body fixed for
    a later take, whose root translation walks on the take's own estimate. Offline capture
    builds every frame on the final estimate, so the take captured on its own file is itself to
    the bit; another take of the same person gets that skeleton whatever its own frames say,
    and its own walk body, in a stream too."""
    other = synthesize_recording(procedural_walk(seconds=100 / 60, seed=5), "clean", seed=6)
    for mode in ("sequence", "stream"):
        calib = Pipeline(model, CaptureConfig(mode=mode)).capture(_stripped(rec))
        path = _save_take(calib, tmp_path / f"calib-{mode}.npz")
        saved = load_capture(path)
        assert np.array_equal(saved["rest_offsets"], calib.offsets.numpy()), mode  # metres, parent frames
        for key, b in (("body_fit_offsets", calib.body.fit_offsets),
                       ("body_track_offsets", calib.body.track_offsets)):
            assert (key in saved) == (b is not None), key
            assert b is None or np.array_equal(saved[key], b.numpy()), key
        pipe = Pipeline(model, CaptureConfig(body=f"file:{path}", mode=mode))
        assert pipe.offsets(rec.rest_offsets) == (None, f"file:{path}")  # never the Recording's
        again, later = pipe.capture(_stripped(rec)), pipe.capture(rec)  # the truth left in: unread
        for cap in (again, later):
            assert torch.equal(cap.offsets, calib.offsets), mode
            assert cap.body.size == pytest.approx(calib.body.size, abs=1e-4), mode  # the meta's figures
        assert torch.equal(again.local_rot, later.local_rot) and torch.equal(again.trans, later.trans), mode
        if mode == "sequence":
            assert torch.equal(again.local_rot, calib.local_rot) and torch.equal(again.trans, calib.trans)
        own = Pipeline(model, CaptureConfig(mode=mode)).capture(_stripped(other))
        reused = pipe.capture(_stripped(other))
        assert not torch.equal(own.offsets, calib.offsets)  # its own frames would give another body
        assert torch.equal(reused.offsets, calib.offsets), mode
        _, fk = forward_kinematics(reused.local_rot, calib.offsets, reused.trans)
        assert torch.allclose(reused.joints, fk, atol=1e-5), mode  # every frame on it, not only the last
        def fit(c):  # the body the refinement fitted on (None: the skeleton)
            return c.offsets if c.body.fit_offsets is None else c.body.fit_offsets

        assert torch.equal(fit(reused), fit(calib)), mode
        walk = own.body.offsets if own.body.track_offsets is None else own.body.track_offsets
        assert torch.equal(reused.body.track_offsets, walk), mode  # the take's own: its camera's size
        chained = load_capture(_save_take(reused, tmp_path / f"again-{mode}.npz"))  # and passes it on
        assert np.array_equal(chained["rest_offsets"], saved["rest_offsets"]), mode


def test_several_body_files_pool_their_bodies(model, rec, tmp_path):
    """``file:A.npz,B.npz``: each bone the mean of the takes' lengths (metres) along their mean
    direction, the refinement's body likewise; one take's body, or a take pooled with itself,
    is that take's."""
    other = synthesize_recording(procedural_walk(seconds=100 / 60, seed=5), "clean", seed=6)
    takes = [Pipeline(model).capture(_stripped(r)) for r in (rec, other)]
    a, b = (_save_take(c, tmp_path / f"take{i}.npz") for i, c in enumerate(takes))
    pooled = Pipeline(model, CaptureConfig(body=f"file:{a},{b}")).fixed_body
    lengths = torch.stack([c.offsets.norm(dim=-1) for c in takes]).mean(0)
    assert torch.allclose(pooled.offsets.norm(dim=-1), lengths, atol=1e-6)
    mean_dir = torch.nn.functional.normalize(takes[0].offsets + takes[1].offsets, dim=-1)
    assert torch.allclose(pooled.offsets, mean_dir * lengths[:, None], atol=1e-6)
    assert pooled.size == pytest.approx((takes[0].body.size + takes[1].body.size) / 2, abs=1e-4)
    assert pooled.frames == takes[0].body.frames + takes[1].body.frames
    same = Pipeline(model, CaptureConfig(body=f"file:{a},{a}")).fixed_body
    assert torch.allclose(same.offsets, takes[0].offsets, atol=1e-6)
    cap = Pipeline(model, CaptureConfig(body=f"file:{a},{b}")).capture(_stripped(rec))
    assert torch.equal(cap.offsets, pooled.offsets)
    with pytest.raises(InputError, match="missing.npz: is not a file"):
        Pipeline(model, CaptureConfig(body=f"file:{a},{tmp_path / 'missing.npz'}"))
    # another model's rest directions: a bone turned by 10 degrees pools along the mean direction,
    # by 30 it is refused (not one model's estimates)
    arrays = load_capture(a)
    v = arrays["rest_offsets"][18].astype(np.float64)  # the left elbow's bone
    u = v / np.linalg.norm(v)
    w = np.cross(u, [0.0, 0.0, 1.0])
    w /= np.linalg.norm(w)  # perpendicular to it
    for deg in (10.0, 30.0):
        bent = arrays | {"rest_offsets": arrays["rest_offsets"].copy()}
        r = np.deg2rad(deg)
        bent["rest_offsets"][18] = np.linalg.norm(v) * (np.cos(r) * u + np.sin(r) * w)
        path = save_npz_atomic(tmp_path / f"bent{deg:.0f}.npz", bent)
        if deg < 20:
            mixed = Pipeline(model, CaptureConfig(body=f"file:{a},{path}")).fixed_body.offsets[18].double()
            between = np.rad2deg(np.arccos(float(torch.nn.functional.cosine_similarity(
                mixed, torch.from_numpy(arrays["rest_offsets"][18]).double(), dim=0))))
            assert between == pytest.approx(deg / 2, abs=0.01)
        else:
            with pytest.raises(InputError, match="rest directions differ by up to 30 degrees"):
                Pipeline(model, CaptureConfig(body=f"file:{a},{path}"))


@pytest.mark.parametrize("change, needle", [
    (lambda a: a.pop("rest_offsets"), "has no rest_offsets"),
    (lambda a: a.update(rest_offsets=a["rest_offsets"][:20]), "rest_offsets must be (24, 3) metres"),
    (lambda a: a["rest_offsets"].__setitem__((5, 1), np.nan), "rest_offsets has 1 non-finite values"),
    (lambda a: a.update(rest_offsets=a["rest_offsets"] * 100), "not a skeleton in metres"),
    (lambda a: a.update(body_fit_offsets=a["rest_offsets"][:, :2]), "body_fit_offsets must be (24, 3)"),
    (lambda a: a.update(format=np.array("diffcap-recording")), "not a diffcap-capture file"),
    (lambda a: a.update(rest_offsets=np.full((24, 3), "x")), "rest_offsets must be numbers"),
])
def test_a_bad_body_file_is_refused_naming_it(model, rec, tmp_path, change, needle):
    good = load_capture(_save_take(Pipeline(model).capture(_stripped(rec)), tmp_path / "calib.npz"))
    change(good)
    bad = save_npz_atomic(tmp_path / "bad.npz", good)
    with pytest.raises(InputError, match=re.escape(needle)) as e:
        Pipeline(model, CaptureConfig(body=f"file:{bad}"))
    assert "bad.npz" in str(e.value)
    with pytest.raises(InputError, match="missing.npz: is not a file"):
        Pipeline(model, CaptureConfig(body=f"file:{tmp_path / 'missing.npz'}"))


def test_stature_counts_the_height_bones_along_the_neutral_directions():
    """``stature_of``: the head joint's rest height above the ankles, relative to the neutral
    body's 1.474 m at 1.70 m, each bone's length laid along the neutral body's rest direction."""
    neutral = Skeleton.smpl_neutral().offsets
    assert stature_of(neutral) == pytest.approx(NEUTRAL_STATURE_M)
    assert stature_of(neutral * 1.1) == pytest.approx(1.1 * NEUTRAL_STATURE_M)
    arms = neutral.clone()
    arms[13:] *= 2.0  # collars, shoulders, arms, hands (and the head: 15)
    arms[15] = neutral[15]
    assert stature_of(arms) == pytest.approx(NEUTRAL_STATURE_M)  # width is not height
    neck = neutral.clone()
    neck[12] *= 2.0  # spine3 -> neck, 21.6 cm, almost straight up
    rise = float(neutral[12, 1])  # its vertical part, metres
    assert stature_of(neck) == pytest.approx(NEUTRAL_STATURE_M * (1.474 + rise) / 1.474, rel=1e-3)
    # a rig's own rest directions do not count: the same lengths turned sideways, the same stature
    turned = neutral.norm(dim=-1, keepdim=True) * torch.tensor([1.0, 0.0, 0.0])
    assert stature_of(turned) == pytest.approx(NEUTRAL_STATURE_M)


def test_refinement_defaults_come_from_the_checkpoint_and_the_config_decides(model, tmp_path):
    m = TwoStageModel(model.config)
    m.load_state_dict(model.state_dict())
    m.capture_defaults = {"refine": RefineConfig(iters=3).to_dict()}
    path = save_checkpoint(m, tmp_path / "ckpt")
    assert json.loads((path / "config.json").read_text())["capture"]["refine"]["iters"] == 3
    loaded = load_checkpoint(path)
    assert Pipeline(loaded).refine == RefineConfig(iters=3)
    assert Pipeline(loaded, CaptureConfig(refine=False)).refine is None
    assert Pipeline(loaded, CaptureConfig(method="diffcap-no-camera")).refine is None
    assert Pipeline(model).refine is None  # a checkpoint made without refinement settings
    # Older checkpoints kept the block inside the model config: still read.
    header = json.loads((path / "config.json").read_text())
    header["model"]["refine"] = header.pop("capture")["refine"]
    (path / "config.json").write_text(json.dumps(header))
    assert Pipeline(load_checkpoint(path)).refine == RefineConfig(iters=3)
    applied = Pipeline(load_checkpoint(path)).applied()
    assert applied["refine"]["iters"] == 3 and applied["mode"] == "sequence" and applied["stride"] == 30


def test_stream_mode_equals_window_mode_and_a_live_engine(model, rec):
    # On the Recording's bones (the estimated body: tests/inference/test_body_estimate.py).
    off = Pipeline(model, CaptureConfig(mode="window", stride=10, body="recording")).capture(rec)
    live_cfg = CaptureConfig(mode="stream", body="recording")
    streamed = Pipeline(model, live_cfg).capture(rec)  # serve's stride 10
    assert streamed.local_rot.shape == off.local_rot.shape
    assert (streamed.local_rot - off.local_rot).abs().max() < 1e-4
    assert (streamed.joints - off.joints).norm(dim=-1).max() < 1e-4  # metres
    eng = Pipeline(model, live_cfg).stream(rec.K, rec.cam_R, rec.cam_t, rec.fps,
                                           rest_offsets=rec.rest_offsets)
    parts = [eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
             for t in range(rec.num_frames)] + [eng.flush()]
    live = torch.cat([p.local_rot for p in parts if p is not None])
    assert torch.equal(live, streamed.local_rot)


def test_an_imu_only_source_streams_as_diffcap_no_camera(model, rec):
    nocam_cfg = CaptureConfig(mode="window", stride=10, method="diffcap-no-camera", body="recording")
    nocam = Pipeline(model, nocam_cfg).capture(rec)
    live_cfg = CaptureConfig(mode="stream", body="recording")
    eng = Pipeline(model, live_cfg).stream(rec.K, rec.cam_R, rec.cam_t, rec.fps,
                                           rest_offsets=rec.rest_offsets, use_camera=False)
    assert eng.cfg.method == "diffcap-no-camera" and eng.refine is None
    parts = [eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
             for t in range(rec.num_frames)] + [eng.flush()]
    assert (torch.cat([p.local_rot for p in parts if p is not None]) - nocam.local_rot).abs().max() < 1e-4


def test_settings_that_do_not_apply_are_refused(model):
    with pytest.raises(InputError, match="no model for method|needs its own baseline"):
        Pipeline(model, CaptureConfig(method="imu-only"))
    assert Pipeline(model, CaptureConfig(guidance=3.0)).sampler.guidance == 3.0
    assert Pipeline(model, CaptureConfig(steps=2)).sampler.num_steps == 2
    nocam = Pipeline(model, CaptureConfig(method="diffcap-no-camera", guidance=3.0))
    assert nocam.applied()["guidance"] == 1.0
    assert np.isclose(Pipeline(model, CaptureConfig(guidance=3.0)).applied(camera=False)["guidance"], 1.0)


def test_the_jdm_ddim_steps_and_guided_steps_come_from_the_checkpoint_unless_overridden(model):
    """A checkpoint's sampler may give the JDM fewer steps than the PDM and guide only its
    first ones; ``steps`` sets both models' K (the paper's), ``jdm_ddim_steps`` / ``guided_steps``
    each part; what a capture ran is in ``applied()``."""
    from dataclasses import replace

    m = TwoStageModel(model.config).eval()
    m.load_state_dict(model.state_dict())
    m.config = replace(model.config, sampler=replace(model.config.sampler, guidance=4.0, jdm_ddim_steps=2,
                                                     guided_steps=1))

    def ran(**over):
        a = Pipeline(m, CaptureConfig(**over)).applied()
        return a["steps"], a["jdm_ddim_steps"], a["guided_steps"]

    assert ran() == (5, 2, 1)
    assert ran(steps=5) == (5, 5, 1)  # both models at K = 5, still guided on the first step
    assert ran(jdm_ddim_steps=3, guided_steps=3) == (5, 3, 3)
    assert ran(guided_steps=9) == (5, 2, 2)
    assert ran(guidance=1.0) == (5, 2, 0)  # nothing to guide
    assert ran(method="diffcap-no-camera")[2] == 0
    with pytest.raises(ValueError, match="jdm_ddim_steps must be an integer >= 1"):
        CaptureConfig(jdm_ddim_steps=0)


def test_the_timestep_spacing_comes_from_the_checkpoint_unless_overridden(model):
    """``spacing`` sets both models' spacing (clearing the checkpoint's ``jdm_spacing``),
    ``jdm_spacing`` the JDM's; the timesteps a capture visited are in ``applied()``."""
    from dataclasses import replace

    m = TwoStageModel(model.config).eval()
    m.load_state_dict(model.state_dict())
    m.config = replace(model.config, sampler=replace(model.config.sampler, num_steps=2, spacing="trailing",
                                                     jdm_spacing="official"))

    def ran(**over):
        a = Pipeline(m, CaptureConfig(**over)).applied()
        return a["jdm_timesteps"], a["timesteps"]

    assert ran() == ([500, 0], [999, 499])
    assert ran(spacing="official") == ([500, 0], [500, 0])
    assert ran(spacing="trailing") == ([999, 499], [999, 499])
    assert ran(jdm_spacing="trailing") == ([999, 499], [999, 499])
    assert ran(steps=5, spacing="official") == ([800, 600, 400, 200, 0],) * 2
    with pytest.raises(ValueError, match="jdm_spacing must be one of"):
        CaptureConfig(jdm_spacing="leading")
    # Steps and spacing are checked together: 37 trailing steps exist, 37 official ones do not.
    m.config = replace(model.config, sampler=replace(model.config.sampler, spacing="official",
                                                     jdm_spacing=None))
    assert len(ran(steps=37, spacing="trailing")[1]) == 37
    assert len(ran(jdm_ddim_steps=37, jdm_spacing="trailing")[0]) == 37
    with pytest.raises(ValueError, match="no integer stride gives 37"):
        Pipeline(m, CaptureConfig(steps=37))


def test_a_recording_at_another_frame_rate_is_refused(model, rec):
    from dataclasses import replace

    with pytest.raises(InputError, match=r"take\.npz: recorded at 30 fps; the model runs at 60 fps"):
        Pipeline(model).capture(replace(rec, fps=30.0), where="take.npz")


def test_the_int8_path_runs_the_quantised_copy_also_given_models_by_method(model):
    for models in (model, {"diffcap": model}):
        pipe = Pipeline(models, CaptureConfig(path="int8"))
        assert pipe.net is not model and pipe._net_models()["diffcap"] is pipe.net


def _stripped(rec):
    """The Recording without its skeleton and ground truth (what a real capture has)."""
    return rec.without_truth()
