"""Comparison methods and ablations: shapes, switching, invariances, checkpoints, predict, training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from diffcap.data.features import Features, recording_features
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.errors import InputError
from diffcap.geometry import matrix_to_quat, quat_lerp_sign_checked, quat_to_matrix, sixd_to_matrix
from diffcap.inference.methods import capture_method, method_features, predict
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.models import ModelConfig, NormStats, TwoStageModel, load_checkpoint, save_checkpoint
from diffcap.models.baselines import (
    BASELINE_METHODS,
    LIVE_THRESHOLDS,
    METHOD_NAMES,
    TRAINABLE_METHODS,
    BaselineConfig,
    build_baseline,
    load_method,
    load_weights,
    read_method,
    save_method_checkpoint,
    visual_weight,
)
from diffcap.train.baselines import train_method
from diffcap.train.dataset import ShardDataset

B, T = 2, 60


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _stats() -> NormStats:
    base = NormStats.identity().__dict__
    return NormStats(**{k: v + 0.1 if k.endswith("_mean") else v * 2.0 for k, v in base.items()})


def _baseline(method: str):
    torch.manual_seed(0)
    return build_baseline(BaselineConfig.from_preset(method, "tiny", stats=_stats())).eval()


def _diffcap() -> TwoStageModel:
    torch.manual_seed(0)
    return TwoStageModel(ModelConfig.from_preset("tiny", stats=_stats())).eval()


def _model(method: str):
    return _diffcap() if method in ("diffcap", "diffcap-no-camera") else _baseline(method)


def _features(n: int, seed: int = 0, conf: float | None = None) -> Features:
    g = torch.Generator().manual_seed(seed)
    kp = torch.randn(n, 33, 3, generator=g)
    kp[..., 2] = torch.rand(n, 33, generator=g) if conf is None else conf
    root = torch.linalg.qr(torch.randn(n, 3, 3, generator=g)).Q
    return Features(imu=torch.randn(n, 72, generator=g), kp=kp, root_ori=root)


def _assert_pose(joints: torch.Tensor, rot: torch.Tensor, n: int) -> None:
    assert joints.shape == (n, 23, 3) and rot.shape == (n, 24, 3, 3)
    assert torch.isfinite(joints).all() and torch.isfinite(rot).all()
    eye = torch.eye(3).expand(n, 24, 3, 3)
    torch.testing.assert_close(rot @ rot.transpose(-1, -2), eye, atol=1e-4, rtol=0)


def _net_outputs(model, imu, kp) -> list[torch.Tensor]:
    """One forward pass of the method's trainable networks (training's entry points)."""
    t = torch.full((B,), 500)
    method = model.method
    if method == "imu-only":
        return list(model(imu))
    if method == "vision-only":
        return list(model(kp))
    if method == "robustcap-style":
        return [x for branch in model(imu, kp) for x in branch]
    if method == "one-stage":
        return [model.net(torch.randn(B, T, 144), t, imu, kp)]
    joints = model.jdm(torch.randn(B, T, 69), t, imu, kp, torch.tensor([True, False]))
    return [joints, model.pdm(torch.randn(B, T, 144), t, joints, imu)]


@pytest.mark.parametrize("method", BASELINE_METHODS)
def test_network_shapes(method):
    model = _baseline(method)
    outs = _net_outputs(model, torch.randn(B, T, 72), torch.randn(B, T, 33, 3))
    expected = {
        "imu-only": [69, 144],
        "vision-only": [69, 144],
        "robustcap-style": [69, 144, 69, 144],
        "one-stage": [144],
    }.get(method, [69, 144])
    assert [tuple(o.shape) for o in outs] == [(B, T, d) for d in expected]


@pytest.mark.parametrize("method", METHOD_NAMES)
@pytest.mark.parametrize("n", [45, 157])
def test_predict_returns_every_frame(method, n):
    joints, rot = predict(
        method,
        {method: _model(method)} if method != "diffcap-no-camera" else {"diffcap": _diffcap()},
        _features(n),
        stride=30,
        seed=3,
    )
    _assert_pose(joints, rot, n)


def test_predict_does_not_depend_on_batching():
    model, f = _baseline("both-as-sequence"), _features(157)
    a = predict("both-as-sequence", model, f, batch_windows=64)
    b = predict("both-as-sequence", model, f, batch_windows=2)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, atol=1e-4, rtol=0)


def test_predict_rejects_the_wrong_model():
    with pytest.raises(ValueError, match="needs its own baseline"):
        predict("imu-only", _baseline("vision-only"), _features(45))
    with pytest.raises(ValueError, match="TwoStageModel"):
        predict("diffcap", _baseline("imu-only"), _features(45))
    with pytest.raises(ValueError, match="unknown method"):
        predict("pip", _diffcap(), _features(45))


def test_visual_weight_follows_robustcap_thresholds():
    c = torch.tensor([0.0, 0.5, 0.7, 0.75, 0.8, 0.9, 1.0])
    torch.testing.assert_close(visual_weight(c, 0.7, 0.8), torch.tensor([0, 0, 0, 0.5, 1, 1, 1.0]))
    torch.testing.assert_close(visual_weight(c, *LIVE_THRESHOLDS), torch.tensor([0, 0, 0, 0, 0, 1, 1.0]))


def _branches(
    model, f: Features
) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    with torch.no_grad():
        outs = model(model.norm_imu(f.imu[None]), model.norm_kp(f.kp[None]))
    return tuple((model.denorm_joints(j)[0], sixd_to_matrix(model.denorm_rot6d(r))[0]) for j, r in outs)


@pytest.mark.parametrize("conf, branch", [(0.9, "visual"), (0.5, "inertial"), (0.75, "half")])
def test_robustcap_switches_on_keypoint_confidence(conf, branch):
    model, f = _baseline("robustcap-style"), _features(T, conf=conf)
    joints, rot = predict("robustcap-style", model, f)
    inertial, visual = _branches(model, f)
    assert not torch.allclose(inertial[0], visual[0], atol=1e-3)
    if branch == "half":
        want_j = (inertial[0] + visual[0]) / 2
        q = quat_lerp_sign_checked(
            matrix_to_quat(inertial[1]), matrix_to_quat(visual[1]), torch.full((T, 24), 0.5)
        )
        want_r = quat_to_matrix(q)
    else:
        want_j, want_r = inertial if branch == "inertial" else visual
    torch.testing.assert_close(joints, want_j, atol=1e-4, rtol=0)
    torch.testing.assert_close(rot, want_r, atol=1e-4, rtol=0)


def test_robustcap_live_thresholds_are_an_option():
    model, f = _baseline("robustcap-style"), _features(T, conf=0.85)
    inertial, visual = _branches(model, f)
    torch.testing.assert_close(predict("robustcap-style", model, f)[0], visual[0], atol=1e-4, rtol=0)
    live = predict("robustcap-style", model, f, thresholds=LIVE_THRESHOLDS)[0]
    torch.testing.assert_close(live, inertial[0], atol=1e-4, rtol=0)


def test_vision_only_ignores_the_imus_and_imu_only_the_keypoints():
    f, g = _features(157, seed=0), _features(157, seed=1)
    vision, imu = _baseline("vision-only"), _baseline("imu-only")
    other_imu = Features(imu=g.imu, kp=f.kp, root_ori=g.root_ori)
    other_kp = Features(imu=f.imu, kp=g.kp, root_ori=f.root_ori)
    for x, y in zip(
        predict("vision-only", vision, f), predict("vision-only", vision, other_imu), strict=True
    ):
        torch.testing.assert_close(x, y, atol=0, rtol=0)
    for x, y in zip(predict("imu-only", imu, f), predict("imu-only", imu, other_kp), strict=True):
        torch.testing.assert_close(x, y, atol=0, rtol=0)
    # A method that uses both does see the keypoints change, once they are confident.
    robust, seen, seen_other = _baseline("robustcap-style"), _features(T, conf=0.9), _features(T, 1, conf=0.9)
    other_kp = Features(imu=seen.imu, kp=seen_other.kp, root_ori=seen.root_ori)
    assert not torch.allclose(
        predict("robustcap-style", robust, seen)[0], predict("robustcap-style", robust, other_kp)[0]
    )


@pytest.mark.parametrize("method", ["vision-only", "one-stage", "diffcap-no-camera"])
def test_capture_takes_the_root_from_the_pelvis_imu(method):
    rec = synthesize_recording(procedural_walk(1.0, seed=0), "clean", seed=0)
    models = {"diffcap": _diffcap(), method: _model(method)}
    cap = capture_method(method, models, rec)
    assert cap.local_rot.shape == (rec.num_frames, 24, 3, 3) and cap.joints.shape == (rec.num_frames, 24, 3)
    torch.testing.assert_close(cap.local_rot[:, 0], method_features(rec, method).root_ori)


@pytest.mark.parametrize("method", BASELINE_METHODS)
def test_checkpoint_round_trip(method, tmp_path):
    model = _baseline(method)
    path = save_method_checkpoint(model, tmp_path / "ckpt")
    header = json.loads((path / "config.json").read_text())
    assert header["format"] == "diffcap-checkpoint" and header["method"] == method == read_method(path)
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors"]
    loaded = load_method(path)
    assert type(loaded) is type(model) and loaded.config == model.config and not loaded.training
    f = _features(T)
    for x, y in zip(predict(method, model, f), predict(method, loaded, f), strict=True):
        torch.testing.assert_close(x, y, atol=0, rtol=0)
    with pytest.raises(FileExistsError):
        save_method_checkpoint(model, path)


def test_diffcap_checkpoints_load_as_diffcap(tmp_path):
    path = save_checkpoint(_diffcap(), tmp_path / "ckpt")
    assert read_method(path) == "diffcap" and isinstance(load_method(path), TwoStageModel)
    baseline = save_method_checkpoint(_baseline("imu-only"), tmp_path / "imu")
    with pytest.raises(InputError):
        load_checkpoint(baseline)  # a baseline is never mistaken for a DiffCap model


@pytest.fixture(scope="module")
def walk_data(tmp_path_factory) -> ShardDataset:
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("shards")
    for s in range(2):
        rec = synthesize_recording(procedural_walk(2.0, seed=s), "clean", seed=s)
        f = recording_features(rec)
        np.savez(
            folder / f"walk_{s}.npz",
            imu_0=f.imu.numpy(),
            kp_0=f.kp.numpy(),
            joints_root=f.joints_root.numpy(),
            rot6d_root=f.rot6d_root.numpy(),
            meta=np.array(json.dumps({"name": f"walk_{s}"})),
        )
    return ShardDataset(folder)


def test_imu_only_training_reduces_the_loss(walk_data, tmp_path):
    history = train_method(
        "imu-only",
        "unused",
        tmp_path / "run",
        steps=20,
        batch=8,
        lr=1e-3,
        preset="tiny",
        seed=0,
        data=walk_data,
        device="cpu",
        log_every=5,
    )
    losses = history["net"]
    assert len(losses) == 4 and losses[-1] < 0.7 * losses[0], losses
    logs = [json.loads(line) for line in (tmp_path / "run" / "loss.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logs] == [5, 10, 15, 20]
    loaded = load_method(tmp_path / "run" / "checkpoint")
    assert loaded.method == "imu-only" and loaded.config.stats == walk_data.stats()


def test_a_baseline_run_resumes_only_when_asked(walk_data, tmp_path):
    def run(steps: int, resume: bool) -> dict[str, list[float]]:
        return train_method("imu-only", "unused", tmp_path, steps=steps, batch=4, preset="tiny",
                            data=walk_data, device="cpu", log_every=1, resume=resume)

    run(3, resume=False)
    assert len(run(5, resume=True)["net"]) == 2  # steps 4 and 5, with the saved optimiser
    state = torch.load(tmp_path / "train_state.pt", weights_only=True)
    assert state["step"] == 5 and int(state["opt_net"]["state"][0]["step"]) == 5
    assert len(run(2, resume=False)["net"]) == 2  # afresh, from step 0
    logs = [json.loads(line)["step"] for line in (tmp_path / "loss.jsonl").read_text().splitlines()]
    assert logs == [1, 2]  # a fresh run replaces the old run's log with its own
    assert torch.load(tmp_path / "train_state.pt", weights_only=True)["step"] == 2


@pytest.mark.parametrize("method", [m for m in TRAINABLE_METHODS if m not in ("diffcap", "imu-only")])
def test_every_method_trains(method, walk_data, tmp_path):
    history = train_method(
        method,
        "unused",
        tmp_path / "run",
        steps=2,
        batch=4,
        preset="tiny",
        data=walk_data,
        device="cpu",
        log_every=1,
    )
    assert all(np.isfinite(v).all() and len(v) == 2 for v in history.values())
    assert load_method(tmp_path / "run" / "checkpoint").method == method


def test_no_diffusion_reuses_a_diffcap_jdm(walk_data, tmp_path):
    source = _diffcap()
    save_checkpoint(source, tmp_path / "diffcap")
    history = train_method(
        "no-diffusion",
        "unused",
        tmp_path / "run",
        steps=2,
        batch=4,
        preset="tiny",
        data=walk_data,
        device="cpu",
        log_every=1,
        jdm_from=tmp_path / "diffcap",
    )
    assert history["jdm"] == [] and len(history["pdm"]) == 2
    model = load_method(tmp_path / "run" / "checkpoint")
    assert model.config.stats == source.config.stats
    jdm = {k: v for k, v in load_weights(tmp_path / "run" / "checkpoint").items() if k.startswith("jdm.")}
    for k, v in source.state_dict().items():
        if k.startswith("jdm."):
            torch.testing.assert_close(jdm[k], v, atol=0, rtol=0)
    with pytest.raises(ValueError, match="differs"):
        train_method(
            "no-diffusion",
            "unused",
            tmp_path / "x",
            steps=1,
            preset="small",
            data=walk_data,
            device="cpu",
            jdm_from=tmp_path / "diffcap",
        )
    with pytest.raises(ValueError, match="no JDM"):
        train_method(
            "imu-only",
            "unused",
            tmp_path / "y",
            steps=1,
            preset="tiny",
            data=walk_data,
            device="cpu",
            jdm_from=tmp_path / "diffcap",
        )


def test_a_baseline_samples_both_stages_with_one_sampler_whatever_its_config_says():
    """A baseline built around a DiffCap JDM once inherited the JDM-only sampling fields; it
    samples both stages with its one sampler, and ``applied()`` says so."""
    from dataclasses import replace

    from diffcap.inference.pipeline import CaptureConfig, Pipeline

    m = _baseline("both-as-condition")
    m.config = replace(m.config, sampler=replace(m.config.sampler, num_steps=2, spacing="trailing",
                                                 jdm_spacing="official", jdm_ddim_steps=3, guided_steps=1))
    a = Pipeline(m, CaptureConfig(method="both-as-condition")).applied()
    assert a["timesteps"] == a["jdm_timesteps"] == [999, 499] and a["guided_steps"] == 0


@pytest.mark.parametrize("setting", [{"guidance": 3.0}, {"jdm_ddim_steps": 2}, {"guided_steps": 1},
                                     {"jdm_spacing": "trailing"}])
def test_diffcap_only_sampling_settings_are_refused_for_a_baseline(setting):
    """A baseline samples its stages with one sampler and no guidance: a setting it would
    ignore (while the capture's settings record it) is refused, naming the setting."""
    from diffcap.inference.pipeline import CaptureConfig, Pipeline

    name = next(iter(setting))
    with pytest.raises(InputError, match=f"{name} applies to DiffCap models"):
        Pipeline(_baseline("both-as-condition"), CaptureConfig(method="both-as-condition", **setting))


def test_baselines_build_the_estimated_body_on_diffcaps_rest_directions():
    """A benchmark's baselines train on the same rigs as DiffCap: where their own checkpoint has
    no ``capture.rest_directions``, their estimated body takes DiffCap's."""
    diffcap = _diffcap()
    dirs = [[0.0, 0.0, 0.0]] + [[0.0, 1.0, 0.0]] * 23
    diffcap.capture_defaults = {"rest_directions": dirs}
    models = {"diffcap": diffcap, "imu-only": _baseline("imu-only")}
    for method in ("diffcap", "imu-only"):
        got = Pipeline(models, CaptureConfig(method=method)).rest_directions
        assert got is not None and np.allclose(got, dirs), method
    alone = Pipeline({"imu-only": _baseline("imu-only")}, CaptureConfig(method="imu-only"))
    assert alone.rest_directions is None
