import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from diffcap.models import (
    ModelConfig,
    NormStats,
    TwoStageModel,
    load_checkpoint,
    read_checkpoint_config,
    sample_window,
    save_checkpoint,
)


def _model() -> TwoStageModel:
    torch.manual_seed(0)
    base = NormStats.identity().__dict__
    stats = NormStats(**{k: v + 0.25 if k.endswith("_mean") else v * 3.0 for k, v in base.items()})
    return TwoStageModel(ModelConfig.from_preset("tiny", stats=stats)).eval()


def test_round_trip_gives_identical_outputs(tmp_path):
    model = _model()
    path = save_checkpoint(model, tmp_path / "ckpt")
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    header = json.loads((path / "config.json").read_text())
    assert header["format"] == "diffcap-checkpoint" and header["version"] == 1
    assert "package_version" in header and header["model"]["stats"]["imu_std"][0] == 3.0

    loaded = load_checkpoint(path)
    assert not loaded.training
    assert read_checkpoint_config(path) == model.config
    imu, kp = torch.randn(2, 60, 72), torch.randn(2, 60, 33, 3)
    expected = sample_window(model, imu, kp, generator=torch.Generator().manual_seed(7))
    got = sample_window(loaded, imu, kp, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_overwrite_is_explicit_and_only_of_checkpoints(tmp_path):
    model = _model()
    path = save_checkpoint(model, tmp_path / "ckpt")
    with pytest.raises(FileExistsError):
        save_checkpoint(model, path)
    save_checkpoint(model, path, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    (tmp_path / "other").mkdir()
    with pytest.raises(FileExistsError, match="not a checkpoint"):
        save_checkpoint(model, tmp_path / "other", overwrite=True)


def _edit_header(path, **changes):
    header = json.loads((path / "config.json").read_text())
    header.update(changes)
    (path / "config.json").write_text(json.dumps(header))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda p: _edit_header(p, format="mdm-args"), "format is 'mdm-args'"),
        (lambda p: _edit_header(p, version=2), "checkpoint version 2"),
        (lambda p: (p / "config.json").write_text("{not json"), "unreadable JSON"),
        (lambda p: (p / "model.safetensors").unlink(), "no model.safetensors"),
        (lambda p: (p / "model.safetensors").write_bytes(b"garbage"), "unreadable safetensors"),
    ],
)
def test_bad_checkpoint_gives_one_clear_error(tmp_path, damage, message):
    path = save_checkpoint(_model(), tmp_path / "ckpt")
    damage(path)
    with pytest.raises(ValueError, match=message) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_missing_and_mismatched_tensors_are_named(tmp_path):
    path = save_checkpoint(_model(), tmp_path / "ckpt")
    tensors = load_file(str(path / "model.safetensors"))
    del tensors["pdm.backbone.output_proj.bias"]
    tensors["jdm.kp_proj.weight"] = torch.zeros(3, 3)
    save_file(tensors, str(path / "model.safetensors"))
    with pytest.raises(ValueError) as info:
        load_checkpoint(path)
    text = str(info.value)
    assert str(path) in text
    assert "missing tensors: pdm.backbone.output_proj.bias" in text
    assert "wrong shape" in text and "jdm.kp_proj.weight" in text


def test_config_of_another_size_does_not_load_these_weights(tmp_path):
    path = save_checkpoint(_model(), tmp_path / "ckpt")
    header = json.loads((path / "config.json").read_text())
    header["model"]["pdm"]["latent_dim"] = 64
    (path / "config.json").write_text(json.dumps(header))
    with pytest.raises(ValueError, match="wrong shape"):
        load_checkpoint(path)


def test_not_a_directory(tmp_path):
    with pytest.raises(ValueError, match="not a checkpoint directory"):
        load_checkpoint(tmp_path / "nothing")


def test_interpolation_is_the_weighted_mean_and_refuses_other_statistics(tmp_path):
    from diffcap.errors import InputError
    from diffcap.models.checkpoint import interpolate_checkpoints

    base = _model()
    base.capture_defaults = {"refine": {"kernel_m": 0.02}}
    tuned = _model()
    with torch.no_grad():
        for p in tuned.parameters():
            p.add_(torch.randn_like(p))
    a, b = save_checkpoint(tuned, tmp_path / "tuned"), save_checkpoint(base, tmp_path / "base")
    out = interpolate_checkpoints(a, b, 0.25, tmp_path / "mix")
    mixed = load_checkpoint(out)
    sa, sb, sm = tuned.state_dict(), base.state_dict(), mixed.state_dict()
    for k in sm:  # 0.25 of the fine-tune, 0.75 of the model it started from
        torch.testing.assert_close(sm[k], 0.25 * sa[k] + 0.75 * sb[k], rtol=0, atol=1e-6)
    assert mixed.capture_defaults == {"refine": {"kernel_m": 0.02}}  # B's header
    one = load_checkpoint(interpolate_checkpoints(a, b, 1.0, tmp_path / "one")).state_dict()
    for k in one:  # alpha 1 is the fine-tune itself
        torch.testing.assert_close(one[k], sa[k], rtol=0, atol=0)
    with pytest.raises(ValueError, match="alpha"):
        interpolate_checkpoints(a, b, 1.5, tmp_path / "bad")
    other = TwoStageModel(ModelConfig.from_preset("tiny")).eval()  # identity statistics
    c = save_checkpoint(other, tmp_path / "other")
    with pytest.raises(InputError, match="stats"):
        interpolate_checkpoints(c, b, 0.5, tmp_path / "bad2")
    assert not (tmp_path / "bad2").exists()


def test_several_fine_tunes_are_averaged_first(tmp_path):
    """A soup: alpha * mean(A1, A2, A3) + (1 - alpha) * B, B's header; one config that differs
    is named."""
    from diffcap.errors import InputError
    from diffcap.models.checkpoint import interpolate_checkpoints

    base = _model()
    base.capture_defaults = {"refine": {"kernel_m": 0.02}}
    tuned = []
    for seed in range(3):
        m = _model()
        torch.manual_seed(seed)
        with torch.no_grad():
            for p in m.parameters():
                p.add_(torch.randn_like(p))
        tuned.append(m)
    paths = [save_checkpoint(m, tmp_path / f"t{i}") for i, m in enumerate(tuned)]
    b = save_checkpoint(base, tmp_path / "base")
    soup = load_checkpoint(interpolate_checkpoints(paths, b, 0.5, tmp_path / "soup"))
    sb = base.state_dict()
    for k, v in soup.state_dict().items():
        mean = sum(m.state_dict()[k] for m in tuned) / 3
        torch.testing.assert_close(v, 0.5 * mean + 0.5 * sb[k], rtol=0, atol=1e-6)
    assert soup.capture_defaults == {"refine": {"kernel_m": 0.02}}
    other = save_checkpoint(TwoStageModel(ModelConfig.from_preset("tiny")).eval(), tmp_path / "other")
    with pytest.raises(InputError, match="other"):
        interpolate_checkpoints([paths[0], other], b, 0.5, tmp_path / "bad")
    for twice in ([paths[0], paths[1], paths[0]], [paths[0], b]):  # one part would weigh twice
        with pytest.raises(InputError, match="twice"):
            interpolate_checkpoints(twice, b, 0.5, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
