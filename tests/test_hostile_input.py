"""Hostile input to ``diffcap capture``: each refusal is exit 2 with one line naming the file and
the problem, no traceback, nothing written, no existing file changed."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from diffcap.cli import main
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.models.checkpoint import save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = TwoStageModel(ModelConfig.from_preset("tiny"))
    return save_checkpoint(model, tmp_path_factory.mktemp("c") / "tiny")


@pytest.fixture(scope="module")
def rec_path(tmp_path_factory) -> Path:
    rec = synthesize_recording(procedural_walk(seconds=1.2, seed=0), "clean", seed=0)
    return rec.save(tmp_path_factory.mktemp("r") / "walk.npz")


def _refused(capsys, argv: list[str], *needles: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def test_output_paths_are_checked_before_any_work(ckpt, rec_path, tmp_path, capsys):
    (tmp_path / "x.bvh").mkdir()
    keep = tmp_path / "keep.npz"
    keep.write_bytes(b"precious")
    before = _files(tmp_path)
    base = ["capture", "--inputs", str(rec_path), "--checkpoint", str(ckpt)]
    _refused(capsys, [*base, "--out", str(tmp_path / "x.bvh")], "x.bvh", "existing folder")
    _refused(capsys, [*base, "--out", str(tmp_path / "keep.npz" / "x.bvh")], "keep.npz", "is a file")
    picture = str(tmp_path / "keep.npz" / "p.png")
    _refused(capsys, [*base, "--out", str(tmp_path / "y.npz"), "--picture", picture], "p.png", "is a file")
    _refused(capsys, [*base, "--out", str(tmp_path / "y.txt")], "y.txt", ".npz or .bvh")
    assert _files(tmp_path) == before and not list(tmp_path.glob("*.part"))
    assert not (tmp_path / "y.npz").exists()
    # Folders that do not exist yet are made, for every output.
    new, picture = tmp_path / "new" / "x.bvh", tmp_path / "p" / "x.png"
    assert main([*base, "--out", str(new), "--picture", str(picture)]) == 0
    assert (tmp_path / "new" / "x.bvh").is_file() and (tmp_path / "p" / "x.png").is_file()


@pytest.mark.parametrize("corrupt, needle", [
    (lambda t: {k: (v * 1000).to(torch.int64) for k, v in t.items()}, "torch.int64, expected torch.float32"),
    (lambda t: {k: v.clone().fill_(float("nan")) if i == 3 else v for i, (k, v) in enumerate(t.items())},
     "non-finite values"),
])
def test_checkpoint_weights_of_the_wrong_kind_are_refused(ckpt, rec_path, tmp_path, capsys, corrupt, needle):
    bad = tmp_path / "bad"
    shutil.copytree(ckpt, bad)
    save_file(corrupt(load_file(str(bad / "model.safetensors"))), str(bad / "model.safetensors"))
    _refused(capsys, ["capture", "--inputs", str(rec_path), "--checkpoint", str(bad), "--out",
                      str(tmp_path / "o.npz")], "model.safetensors", needle)
    assert not (tmp_path / "o.npz").exists()


def test_a_result_that_is_not_finite_is_not_written(ckpt, rec_path, tmp_path, capsys):
    with np.load(rec_path) as z:
        data = {k: z[k] for k in z.files}
    data["imu_acc"] = (data["imu_acc"] * 1e30).astype(np.float32)  # finite, and absurd
    huge = tmp_path / "huge.npz"
    np.savez(huge, **data)
    out = tmp_path / "o.npz"
    code = main(["capture", "--inputs", str(huge), "--checkpoint", str(ckpt), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert str(huge) in err or str(out) in err
    assert not out.exists() and not list(tmp_path.glob("*.part"))


def test_a_recording_at_30_fps_is_refused_naming_the_file(ckpt, rec_path, tmp_path, capsys):
    with np.load(rec_path) as z:
        data = {k: z[k] for k in z.files}
    data["fps"] = np.array(30.0, dtype=np.float32)
    slow = tmp_path / "slow.npz"
    np.savez(slow, **data)
    _refused(capsys, ["capture", "--inputs", str(slow), "--checkpoint", str(ckpt), "--out",
                      str(tmp_path / "o.npz")], "slow.npz", "30 fps")


def test_npz_outputs_follow_the_umask(ckpt, rec_path, tmp_path, capsys):
    old = os.umask(0o022)
    try:
        out = tmp_path / "o.npz"
        assert main(["capture", "--inputs", str(rec_path), "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644
    assert json.loads(str(np.load(out)["meta"]))["method"] == "diffcap"


def _flip(a):
    a = a.copy()
    a[5, 2] = -a[5, 2]  # one sensor's matrix mirrored: determinant -1
    return a


@pytest.mark.parametrize("key, change, needle", [
    ("imu_ori", _flip, "reflection"),
    ("cam_R", lambda a: np.zeros_like(a), "non-rotation"),
    ("K", lambda a: np.zeros_like(a), "intrinsics"),
    ("imu_acc", lambda a: a.astype(np.complex64), "real numbers"),
    ("imu_acc", lambda a: a * 1e7, "beyond the plausible"),
    ("kp2d", lambda a: np.concatenate([a[..., :2] * 1e6, a[..., 2:]], -1), "beyond the plausible"),
    ("meta", lambda a: np.array(json.dumps([1, 2])), "JSON object"),
    ("meta", lambda a: np.array("[" * 100000 + "]" * 100000), "not JSON"),
    ("gt_trans", lambda a: a + 1e7, "beyond the plausible"),
])
def test_a_recording_with_impossible_values_is_refused_before_the_model_loads(
        ckpt, rec_path, tmp_path, capsys, key, change, needle):
    with np.load(rec_path) as z:
        data = {k: z[k] for k in z.files}
    data[key] = change(data[key])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **data)
    err = _refused(capsys, ["capture", "--inputs", str(bad), "--checkpoint", str(tmp_path / "none"),
                            "--out", str(tmp_path / "o.npz")], "bad.npz", needle)
    assert key in err
    assert not (tmp_path / "o.npz").exists()


def test_eval_on_a_folder_scores_every_good_file_and_reports_each_bad_one(ckpt, rec_path, tmp_path, capsys):
    folder = tmp_path / "recs"
    folder.mkdir()
    shutil.copy(rec_path, folder / "a_good.npz")
    (folder / "b_corrupt.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with np.load(rec_path) as z:
        data = {k: z[k] for k in z.files}
    np.savez(folder / "c_slow.npz", **(data | {"fps": np.array(30.0, dtype=np.float32)}))
    out = tmp_path / "eval.json"
    code = main(["eval", "--inputs", str(folder), "--checkpoint", str(ckpt), "--json", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert "b_corrupt.npz" in err and "c_slow" in err and "30 fps" in err
    res = json.loads(out.read_text())
    assert res["sequences"] == 1 and [s["name"] for s in res["per_sequence"]] == ["a_good"]
    assert len(res["failed"]) == 2


def test_a_checkpoint_config_that_is_hostile_is_one_error(ckpt, rec_path, tmp_path, capsys):
    out = ["--inputs", str(rec_path), "--out", str(tmp_path / "o.npz")]
    deep = tmp_path / "deep"
    shutil.copytree(ckpt, deep)
    (deep / "config.json").write_text("[" * 100_000 + "]" * 100_000)
    _refused(capsys, ["capture", "--checkpoint", str(deep), *out], "config.json", "nested too deeply")
    huge = tmp_path / "huge"
    shutil.copytree(ckpt, huge)
    header = json.loads((huge / "config.json").read_text())
    header["model"]["jdm"]["latent_dim"] = 10**9
    (huge / "config.json").write_text(json.dumps(header))
    _refused(capsys, ["capture", "--checkpoint", str(huge), *out], "config.json",
             "latent_dim must be an integer in")
    assert not (tmp_path / "o.npz").exists()


def test_render_of_an_empty_or_foreign_file_is_one_error(tmp_path, capsys):
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    _refused(capsys, ["render", str(empty), "--out", str(tmp_path / "x.gif")], "empty.npz",
             "cannot read capture")
    assert not (tmp_path / "x.gif").exists()


@pytest.mark.parametrize("frame_time", ["0", "-0.01", "nan", "inf", "1e6", "1e-9"])
def test_synth_and_preprocess_on_a_folder_write_every_good_file_and_exit_1(tmp_path, capsys, frame_time):
    from bvh_factory import make_bvh
    from diffcap.io.bvh import write_bvh

    src = tmp_path / "mocap"
    src.mkdir()
    write_bvh(make_bvh(frames=90), src / "a_good.bvh")
    write_bvh(make_bvh(frames=90, seed=1), src / "c_good.bvh")
    text = (src / "a_good.bvh").read_text().splitlines()
    text = [f"Frame Time: {frame_time}" if line.startswith("Frame Time:") else line for line in text]
    (src / "b_bad.bvh").write_text("\n".join(text) + "\n")
    out = tmp_path / "recs"
    synth = ["synth", "--data", str(src), "--format", "bvh", "--condition", "oracle"]
    assert main([*synth, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "b_bad.bvh" in err and "Traceback" not in err
    assert sorted(p.name for p in out.glob("*.npz")) == ["a_good.npz", "c_good.npz"]
    shards = tmp_path / "shards"
    assert main(["preprocess", "--data", str(src), "--format", "bvh", "--out", str(shards),
                 "--workers", "1"]) == 1
    assert "b_bad.bvh" in (shards / "errors.txt").read_text()
    assert sorted(p.stem for p in shards.glob("*.npz")) == ["a_good", "c_good"]


def test_absurd_bvh_values_are_reported_under_the_bvh_name(tmp_path, capsys):
    from bvh_factory import make_bvh
    from diffcap.io.bvh import write_bvh

    src = tmp_path / "mocap"
    src.mkdir()
    m = make_bvh(frames=90)
    m.channels[:, :3] = 1e300  # the root's position channels
    write_bvh(m, src / "far.bvh")
    out = tmp_path / "recs"
    synth = ["synth", "--data", str(src), "--format", "bvh", "--condition", "oracle"]
    assert main([*synth, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "far.bvh" in err and "far.npz" not in err and "Traceback" not in err, err
    assert not list(out.glob("*.npz"))


JUNK_COMMANDS = {  # every command that reads a file, given random bytes under the right name
    "capture": ["capture", "--inputs", "{j}.npz", "--out", "{o}/o.npz"],
    "eval": ["eval", "--inputs", "{j}.npz", "--json", "{o}/o.json"],
    "render": ["render", "{j}.npz", "--out", "{o}/o.gif"],
    "replay": ["replay", "{j}.npz", "--server", "127.0.0.1:9"],
    "import-imu": ["import-imu", "--ori", "{j}.pt", "--acc", "{j}.pt", "--out", "{o}/o.npz"],
    "import-imu-raw": ["import-imu", "--raw", "{j}.csv", "--calibration", "{j}.json", "--out", "{o}/o.npz"],
    "calibrate": ["calibrate", "--align", "{j}.csv", "--pose", "{j}.csv", "--out", "{o}/o.json"],
    "synth": ["synth", "--data", "{j}.bvh", "--format", "bvh", "--out", "{o}/recs"],
    "synth-3dpw": ["synth", "--data", "{j}.pkl", "--format", "3dpw", "--out", "{o}/recs"],
    "synth-amass": ["synth", "--data", "{j}.npz", "--format", "amass", "--out", "{o}/recs"],
    "synth-smpl": ["synth", "--data", "{j}.bvh", "--format", "bvh", "--smpl", "{j}.pkl", "--out", "{o}/recs"],
    "preprocess": ["preprocess", "--data", "{j}.bvh", "--format", "bvh", "--out", "{o}/shards"],
    "train": ["train", "--shards", "{d}", "--out", "{o}/run", "--jdm-steps", "1", "--pdm-steps", "1"],
    "train-baselines": ["train-baselines", "--shards", "{d}", "--out", "{o}/tb", "--steps", "1"],
    "train-translation": ["train-translation", "--data", "{j}.bvh", "--format", "bvh", "--out", "{o}/tr"],
    "benchmark": ["benchmark", "--data", "{j}.bvh", "--format", "bvh", "--out", "{o}/bm", "--quick"],
    "demo": ["demo", "--checkpoint", "{d}/ckpt", "--out", "{o}/demo"],
    "source": ["source", "--imu-udp", "9", "--calibration", "{j}.json", "--seconds", "1"],
    "detect": ["detect", "--video", "{j}.mp4", "--out", "{o}/kp.npz"],
    "serve": ["serve", "--checkpoint", "{d}/ckpt", "--port", "0"],
}


@pytest.mark.parametrize("name", sorted(JUNK_COMMANDS))
def test_every_command_refuses_a_junk_file_with_one_error_naming_it(name, tmp_path, capsys):
    junk = tmp_path / "in" / "junk"
    junk.parent.mkdir()
    noise = np.random.default_rng(0).bytes(3000)
    for ext in ("npz", "pt", "csv", "json", "bvh", "pkl", "mp4"):
        junk.with_suffix(f".{ext}").write_bytes(noise)
    (junk.parent / "ckpt").mkdir()
    (junk.parent / "ckpt" / "config.json").write_bytes(noise)
    out = tmp_path / "out"
    out.mkdir()
    argv = [a.format(j=junk, o=out, d=junk.parent) for a in JUNK_COMMANDS[name]]
    code = main(argv)
    err = capsys.readouterr().err
    assert code in (1, 2) and "Traceback" not in err, err
    named = str(junk.parent / "ckpt" / "config.json") if name in ("demo", "serve") else "junk."
    assert named in err, err
    # Nothing but error reports, summaries and empty folders was written.
    written = [p for p in out.rglob("*") if p.is_file() and p.name not in ("errors.txt", "preprocess.json")]
    assert not written, written


def test_an_npz_member_claiming_a_huge_array_is_one_error(ckpt, rec_path, tmp_path, capsys):
    import io
    import zipfile

    bad = tmp_path / "claims.npz"
    with zipfile.ZipFile(rec_path) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            if item.filename == "imu_ori.npy":
                head = io.BytesIO()
                np.lib.format.write_array_header_1_0(
                    head, {"descr": "<f4", "fortran_order": False, "shape": (10**12, 6, 3, 3)})
                dst.writestr(item.filename, head.getvalue() + b"\0" * 64)
            else:
                dst.writestr(item, src.read(item.filename))
    _refused(capsys, ["capture", "--inputs", str(bad), "--checkpoint", str(ckpt), "--out",
                      str(tmp_path / "o.npz")], "claims.npz")


def test_a_body_file_that_is_missing_or_not_a_capture_is_refused_naming_it(ckpt, rec_path, tmp_path, capsys):
    out = tmp_path / "out.npz"
    base = ["capture", "--inputs", str(rec_path), "--checkpoint", str(ckpt), "--out", str(out)]
    _refused(capsys, [*base, "--body", f"file:{tmp_path / 'calib.npz'}"], "calib.npz", "is not a file")
    _refused(capsys, [*base, "--body", f"file:{rec_path}"], "walk.npz", "not a diffcap-capture file")
    calib = tmp_path / "calib.npz"
    assert main([*base[:-1], str(calib)]) == 0  # the calibration take, then the later take on its body
    capsys.readouterr()
    assert main([*base, "--body", f"file:{calib}"]) == 0
    with np.load(out) as z, np.load(calib) as c:
        assert np.array_equal(z["rest_offsets"], c["rest_offsets"])
        assert json.loads(str(z["meta"]))["body"] == f"file:{calib}"  # labelled in the output
    torn = tmp_path / "torn.npz"
    torn.write_bytes(calib.read_bytes()[:200])
    _refused(capsys, [*base, "--body", f"file:{torn}"], "torn.npz", "cannot read capture")
    with np.load(calib) as z:
        arrays = {k: z[k] for k in z.files}
    words = tmp_path / "words.npz"
    np.savez(words, **arrays | {"rest_offsets": np.full((24, 3), "x")})
    _refused(capsys, [*base, "--body", f"file:{words}"], "words.npz", "rest_offsets must be numbers")
    odd = tmp_path / "odd.npz"  # figures in the meta that are no numbers: the arrays are the body
    meta = json.loads(str(arrays["meta"])) | {"body_estimate": {"frames": float("inf"), "size": float("nan")}}
    np.savez(odd, **arrays | {"meta": np.array(json.dumps(meta))})
    assert main([*base, "--body", f"file:{odd}"]) == 0
    comma = tmp_path / "take,1.npz"  # a path with a comma that is a file is one file
    shutil.copy(calib, comma)
    assert main([*base, "--body", f"file:{comma}"]) == 0
