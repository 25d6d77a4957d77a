"""glTF 2.0 output of a capture (``.glb`` / ``.gltf``): read back with pygltflib and posed by this
file's own forward kinematics of the nodes' TRS and the animation samplers, then opened by
three.js's GLTFLoader in a real headless Chromium. Both must put the joints where the capture
has them (within 1 mm), and the SMPL mesh, skinned, where the SMPL model puts its vertices."""

from __future__ import annotations

import base64
import functools
import http.server
import io
import json
import os
import shutil
import struct
import subprocess
import threading
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pygltflib
import pytest
import torch

from diffcap.body.skeleton import forward_kinematics
from diffcap.body.smpl import SmplModel, synthetic_smpl_arrays
from diffcap.cli import main
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.errors import InputError
from diffcap.geometry import axis_angle_to_matrix
from diffcap.indices import JOINT_NAMES, NUM_JOINTS, PARENTS
from diffcap.io.export import load_capture, write_capture
from diffcap.models.checkpoint import save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel

MM = 1e-3
FRAMES = (0, 1, 37, 61, 118)

# ----------------------------------------------------------------------------------------------
# Captures and a small SMPL-like model


def _capture(seed: int = 4, seconds: float = 2.0, offsets: torch.Tensor | None = None,
             shake: float = 0.6) -> SimpleNamespace:
    """A walk, turned 300 degrees about Y over its length and with every joint shaken (by
    ``shake`` radians rms per axis), so that rotations are large and quaternion signs flip;
    joints by FK."""
    seq = procedural_walk(seconds=seconds, seed=seed)
    n = len(seq)
    g = torch.Generator().manual_seed(seed)
    shake = axis_angle_to_matrix(torch.randn(n, NUM_JOINTS, 3, generator=g) * shake)
    spin = axis_angle_to_matrix(torch.tensor([0.0, 1.0, 0.0])[None] * torch.linspace(0, 5.2, n)[:, None])
    local = seq.local_rot @ shake
    local[:, 0] = spin @ local[:, 0]
    off = seq.skeleton.offsets if offsets is None else offsets
    _, joints = forward_kinematics(local.double(), off.double(), seq.trans.double())
    return SimpleNamespace(local_rot=local.float(), trans=seq.trans.float(), joints=joints.float(),
                           fps=seq.fps, offsets=off.float())


def _small_smpl(sparse: bool) -> dict[str, np.ndarray]:
    """A synthetic SMPL-like model of 600 vertices; ``sparse``: no pose blend shapes and at most
    four weights per vertex, so that glTF's linear blend skinning is exactly SMPL's."""
    a = synthetic_smpl_arrays(num_vertices=600, seed=3)
    if sparse:
        a["posedirs"] = np.zeros_like(a["posedirs"])
        w = a["weights"]
        keep = np.argsort(-w, axis=1)[:, :4]
        sw = np.zeros_like(w)
        np.put_along_axis(sw, keep, np.take_along_axis(w, keep, axis=1), axis=1)
        a["weights"] = sw / sw.sum(1, keepdims=True)
    return a


# ----------------------------------------------------------------------------------------------
# An independent reader: accessors, sampler evaluation, node TRS forward kinematics


_NP = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class Gltf:
    def __init__(self, path: Path):
        self.g = pygltflib.GLTF2().load(str(path))
        uri = self.g.buffers[0].uri
        self.blob = self.g.binary_blob() if uri is None else pygltflib.GLTF2.decode_data_uri(uri)
        assert len(self.blob) >= self.g.buffers[0].byteLength

    def accessor(self, i: int) -> np.ndarray:
        acc = self.g.accessors[i]
        view = self.g.bufferViews[acc.bufferView]
        dtype, width = np.dtype(_NP[acc.componentType]), _WIDTH[acc.type]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        stride = view.byteStride or dtype.itemsize * width
        assert stride == dtype.itemsize * width, "this reader takes tightly packed data only"
        a = np.frombuffer(self.blob, dtype=dtype, count=acc.count * width, offset=start)
        return a.reshape(acc.count, width) if width > 1 else a.copy()

    def parents(self) -> list[int]:
        parent = [-1] * len(self.g.nodes)
        for i, node in enumerate(self.g.nodes):
            for c in node.children or []:
                parent[c] = i
        return parent

    def sample(self, sampler, t: float) -> np.ndarray:
        """A LINEAR sampler at time ``t`` (slerp for 4-vectors, i.e. rotations)."""
        assert sampler.interpolation in (None, "LINEAR")
        times, values = self.accessor(sampler.input).astype(np.float64), self.accessor(sampler.output)
        values = values.astype(np.float64)
        if t <= times[0]:
            return values[0]
        if t >= times[-1]:
            return values[-1]
        k = int(np.searchsorted(times, t, side="right")) - 1
        u = (t - times[k]) / (times[k + 1] - times[k])
        a, b = values[k], values[k + 1]
        if values.shape[1] != 4:
            return (1 - u) * a + u * b
        d = float(a @ b)
        if d < 0:
            b, d = -b, -d
        if d > 0.9995:
            q = (1 - u) * a + u * b
        else:
            th = np.arccos(d)
            q = (np.sin((1 - u) * th) * a + np.sin(u * th) * b) / np.sin(th)
        return q / np.linalg.norm(q)

    def world_matrices(self, t: float, animated: bool = True) -> np.ndarray:
        """(nodes, 4, 4) world transforms at time ``t`` of the first animation."""
        trs = []
        for node in self.g.nodes:
            trs.append({"translation": np.array(node.translation or [0, 0, 0], dtype=np.float64),
                        "rotation": np.array(node.rotation or [0, 0, 0, 1], dtype=np.float64),
                        "scale": np.array(node.scale or [1, 1, 1], dtype=np.float64)})
            assert node.matrix is None
        if animated:
            anim = self.g.animations[0]
            for ch in anim.channels:
                trs[ch.target.node][ch.target.path] = self.sample(anim.samplers[ch.sampler], t)
        local = [_trs_matrix(**x) for x in trs]
        parent, world = self.parents(), [None] * len(local)

        def resolve(i: int) -> np.ndarray:
            if world[i] is None:
                world[i] = local[i] if parent[i] < 0 else resolve(parent[i]) @ local[i]
            return world[i]

        return np.stack([resolve(i) for i in range(len(local))])


def _quat_xyzw_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _trs_matrix(translation, rotation, scale) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = _quat_xyzw_matrix(rotation) * scale[None, :]
    m[:3, 3] = translation
    return m


def _joint_nodes(gl: Gltf) -> list[int]:
    names = [n.name for n in gl.g.nodes]
    return [names.index(j) for j in JOINT_NAMES]


def _skinned_vertices(gl: Gltf, t: float) -> np.ndarray:
    """Linear blend skinning of the mesh by the spec: ``sum_k w_k G(joint_k) IBM(joint_k) v``."""
    skin = gl.g.skins[0]
    prim = gl.g.meshes[0].primitives[0]
    world = gl.world_matrices(t)
    ibm = gl.accessor(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    jm = world[skin.joints] @ ibm.astype(np.float64)  # (24, 4, 4)
    v = gl.accessor(prim.attributes.POSITION).astype(np.float64)
    idx, w = gl.accessor(prim.attributes.JOINTS_0), gl.accessor(prim.attributes.WEIGHTS_0).astype(np.float64)
    m = np.einsum("vk,vkab->vab", w, jm[idx])
    return np.einsum("vab,vb->va", m[:, :3, :3], v) + m[:, :3, 3]


# ----------------------------------------------------------------------------------------------
# Round trip through pygltflib


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_round_trip_puts_every_joint_where_the_capture_has_it(tmp_path, suffix):
    cap = _capture()
    n = cap.local_rot.shape[0]
    out = write_capture(tmp_path / "deep" / f"walk{suffix}", cap, {"source": "walk"}, cap.offsets)
    assert out.is_file() and not list(out.parent.glob("*.part"))
    gl = Gltf(out)
    g = gl.g
    assert g.asset.version == "2.0" and g.asset.extras["format"] == "diffcap-capture-gltf"
    assert g.asset.extras["meta"] == {"source": "walk"} and g.asset.extras["frames"] == n
    # The hierarchy: 24 named joints nested as the SMPL tree, the pelvis the scene's root.
    nodes = _joint_nodes(gl)
    parents = gl.parents()
    assert [parents[j] for j in nodes] == [-1 if p < 0 else nodes[p] for p in PARENTS]
    assert g.scenes[g.scene].nodes == [nodes[0]] and not g.meshes
    # Rest translations are the offsets; the rest pose is the bind pose of the skin.
    for j in range(1, NUM_JOINTS):
        np.testing.assert_allclose(g.nodes[nodes[j]].translation, cap.offsets[j].numpy(), atol=1e-6)
    skin = g.skins[0]
    assert skin.joints == nodes and skin.skeleton == nodes[0]
    ibm = gl.accessor(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    rest = gl.world_matrices(0.0, animated=False)[nodes]
    np.testing.assert_allclose(rest @ ibm, np.broadcast_to(np.eye(4), rest.shape), atol=1e-5)
    # One animation: a LINEAR rotation channel per joint and the pelvis translation, keyed at frame / fps.
    (anim,) = g.animations
    paths = sorted((ch.target.node, ch.target.path) for ch in anim.channels)
    assert paths == sorted([(j, "rotation") for j in nodes] + [(nodes[0], "translation")])
    assert {s.interpolation for s in anim.samplers} == {"LINEAR"}
    times = gl.accessor(anim.samplers[0].input)
    np.testing.assert_allclose(times, np.arange(n) / cap.fps, atol=1e-6)
    assert g.accessors[anim.samplers[0].input].max == [pytest.approx((n - 1) / cap.fps)]
    for ch in anim.channels:
        if ch.target.path == "rotation":
            q = gl.accessor(anim.samplers[ch.sampler].output)
            np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    # Independent FK at several frames, and at all of them: within 1 mm of the capture's joints.
    worst = 0.0
    for f in range(n):
        pos = gl.world_matrices(f / cap.fps)[nodes, :3, 3]
        err = np.linalg.norm(pos - cap.joints[f].numpy(), axis=1).max()
        worst = max(worst, err)
        if f in FRAMES:
            assert err < MM, (f, err)
    print(f"{suffix} round trip: max joint error {worst / MM:.4f} mm over {n} frames")
    assert worst < MM


def test_glb_container_is_a_header_a_json_chunk_and_a_bin_chunk(tmp_path):
    cap = _capture(seconds=0.5)
    out = write_capture(tmp_path / "c.glb", cap, {}, cap.offsets)
    data = out.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert (magic, version, length) == (b"glTF", 2, len(data)) and length % 4 == 0
    json_len, json_type = struct.unpack_from("<I4s", data, 12)
    assert json_type == b"JSON" and json_len % 4 == 0
    doc = json.loads(data[20 : 20 + json_len])
    bin_len, bin_type = struct.unpack_from("<I4s", data, 20 + json_len)
    assert bin_type == b"BIN\x00" and bin_len % 4 == 0 and 28 + json_len + bin_len == len(data)
    assert doc["buffers"] == [{"byteLength": bin_len}] and "uri" not in doc["buffers"][0]
    assert all(v["byteOffset"] % 4 == 0 for v in doc["bufferViews"])
    gltf = json.loads((write_capture(tmp_path / "c.gltf", cap, {}, cap.offsets)).read_text())
    (buffer,) = gltf["buffers"]
    assert buffer["uri"].startswith("data:application/octet-stream;base64,")
    embedded = base64.b64decode(buffer["uri"].split(",", 1)[1])
    assert len(embedded) == buffer["byteLength"] and embedded == data[28 + json_len :][: len(embedded)]


def test_smpl_mesh_is_skinned_exactly_as_the_smpl_model_poses_it(tmp_path):
    smpl = SmplModel.from_arrays(_small_smpl(sparse=True))
    cap = _capture(offsets=smpl.shape_offsets().offsets)
    out = write_capture(tmp_path / "body.glb", cap, {}, cap.offsets, smpl=smpl)
    gl = Gltf(out)
    g = gl.g
    (mesh_node,) = [n for n in g.nodes if n.mesh is not None]
    assert mesh_node.skin == 0 and g.nodes.index(mesh_node) in g.scenes[0].nodes
    prim = g.meshes[0].primitives[0]
    v = gl.accessor(prim.attributes.POSITION)
    faces = gl.accessor(prim.indices).reshape(-1, 3)
    assert v.shape == (600, 3) and faces.shape == tuple(smpl.faces.shape)
    np.testing.assert_array_equal(faces, smpl.faces.numpy())
    np.testing.assert_allclose(g.accessors[prim.attributes.POSITION].min, v.min(0), atol=1e-6)
    normals = gl.accessor(prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    idx, w = gl.accessor(prim.attributes.JOINTS_0), gl.accessor(prim.attributes.WEIGHTS_0)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-6)
    dense = np.zeros((600, NUM_JOINTS))
    np.add.at(dense, (np.arange(600)[:, None], idx), w)
    np.testing.assert_allclose(dense, smpl.weights.numpy(), atol=1e-6)
    worst = 0.0
    for f in FRAMES:
        _, want = smpl.forward(cap.local_rot[f : f + 1], pelvis=cap.trans[f : f + 1])
        got = _skinned_vertices(gl, f / cap.fps)
        worst = max(worst, np.linalg.norm(got - want[0].numpy(), axis=1).max())
    print(f"skinned mesh: max vertex error {worst / MM:.4f} mm")
    assert worst < MM


def test_mesh_weights_are_the_top_four_normalised_and_fit_other_bones(tmp_path):
    """A dense-weighted model on bones that are not its own (the neutral body)."""
    arrays = _small_smpl(sparse=False)
    smpl = SmplModel.from_arrays(arrays)
    cap = _capture(seconds=0.5)
    gl = Gltf(write_capture(tmp_path / "b.gltf", cap, {}, cap.offsets, smpl=smpl))
    prim = gl.g.meshes[0].primitives[0]
    idx, w = gl.accessor(prim.attributes.JOINTS_0), gl.accessor(prim.attributes.WEIGHTS_0)
    full = arrays["weights"]
    top = np.sort(full, axis=1)[:, ::-1][:, :4]
    np.testing.assert_allclose(w, top / top.sum(1, keepdims=True), atol=1e-6)
    np.testing.assert_array_equal(idx, np.argsort(-full, axis=1)[:, :4])
    # Bind pose: a vertex bound to one joint only keeps its place relative to that joint.
    rest = gl.world_matrices(0.0, animated=False)[_joint_nodes(gl), :3, 3]
    J = smpl.rest_joints().numpy()
    v = gl.accessor(prim.attributes.POSITION)
    moved = v - arrays["v_template"]
    np.testing.assert_allclose(moved, full @ (rest - J), atol=1e-5)
    skinned = _skinned_vertices(gl, 20 / cap.fps)
    assert np.isfinite(skinned).all() and np.abs(skinned - cap.trans[20].numpy()).max() < 2.5


# ----------------------------------------------------------------------------------------------
# Bad outputs: the usual one-line InputError, nothing written


def test_bad_gltf_output_paths_are_refused_and_nothing_is_written(tmp_path, monkeypatch):
    cap = _capture(seconds=0.5)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "folder.glb").mkdir()
    for bad, words in [(tmp_path / "afile" / "x.glb", "is a file, not a folder"),
                       (tmp_path / "folder.glb", "existing folder"),
                       (tmp_path / "x.obj", ".glb or .gltf")]:  # fmt: skip
        with pytest.raises(InputError, match=words):
            write_capture(bad, cap, {}, cap.offsets)
    with pytest.raises(InputError, match=r"SMPL mesh is written to \.glb or \.gltf only"):
        write_capture(tmp_path / "x.bvh", cap, {}, cap.offsets, smpl=SmplModel.from_arrays(_small_smpl(True)))
    nan = SimpleNamespace(**vars(cap))
    nan.trans = cap.trans.clone()
    nan.trans[3, 1] = float("nan")
    with pytest.raises(InputError, match="not finite"):
        write_capture(tmp_path / "n.glb", nan, {}, cap.offsets)
    # A write that fails at the end leaves the good file it would replace, and no part file.
    good = write_capture(tmp_path / "good.glb", cap, {}, cap.offsets)
    before = good.read_bytes()

    def failing_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("diffcap.atomic.os.replace", failing_replace)
    with pytest.raises(OSError, match="No space"):
        write_capture(good, _capture(seed=5, seconds=0.5), {}, cap.offsets)
    assert good.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "folder.glb", "good.glb"]


# ----------------------------------------------------------------------------------------------
# The command line: diffcap capture --out X.glb [--smpl MODEL]


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = TwoStageModel(ModelConfig.from_preset("tiny"))
    return save_checkpoint(model, tmp_path_factory.mktemp("ck") / "tiny")


def _one_line_error(err: str, *words: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, (w, err)


def test_capture_command_writes_glb_with_the_mesh(tiny_ckpt, tmp_path, capsys):
    torch.set_num_threads(1)
    rec = synthesize_recording(procedural_walk(40 / 60.0, seed=1), "clean", seed=2)
    rec = rec.save(tmp_path / "take.npz")
    smpl_file = tmp_path / "smpl.npz"
    np.savez(smpl_file, **_small_smpl(sparse=False))
    base = ["capture", "--checkpoint", str(tiny_ckpt), "--inputs", str(rec)]
    assert main([*base, "--out", str(tmp_path / "c.npz")]) == 0
    assert main([*base, "--out", str(tmp_path / "out" / "c.glb"), "--smpl", str(smpl_file)]) == 0
    ref = load_capture(tmp_path / "c.npz")
    gl = Gltf(tmp_path / "out" / "c.glb")
    assert gl.g.meshes and gl.g.asset.extras["meta"]["method"] == "diffcap"
    nodes = _joint_nodes(gl)
    for f in (0, 17, 39):
        pos = gl.world_matrices(f / float(ref["fps"]))[nodes, :3, 3]
        assert np.linalg.norm(pos - ref["joints"][f], axis=1).max() < MM
    capsys.readouterr()
    # Bad outputs: exit 2 with one line, before the model runs; nothing written.
    (tmp_path / "afile").write_text("x")
    assert main([*base, "--out", str(tmp_path / "afile" / "c.glb")]) == 2
    _one_line_error(capsys.readouterr().err, "diffcap capture: error", "afile", "not a folder")
    assert main([*base, "--out", str(tmp_path / "c.bvh"), "--smpl", str(smpl_file)]) == 2
    _one_line_error(capsys.readouterr().err, "c.bvh", "--smpl", ".glb")
    assert main([*base, "--out", str(tmp_path / "d.glb"), "--smpl", str(tmp_path / "none.npz")]) == 2
    _one_line_error(capsys.readouterr().err, "none.npz", "not found")
    assert not (tmp_path / "c.bvh").exists() and not (tmp_path / "d.glb").exists()


# ----------------------------------------------------------------------------------------------
# three.js in a real headless Chromium (as tests/live/test_viewer.py drives it)

CHROMIUM = os.environ.get("DIFFCAP_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # WebGL in software
THREE_VERSION = "0.187.0"


def _missing(what: str, require_var: str) -> None:
    """Skip for a missing tool, except where CI asks for it (``require_var`` = 1): fail there."""
    if os.environ.get(require_var) == "1":
        pytest.fail(what)
    pytest.skip(what)


@pytest.fixture(scope="session")
def threejs() -> Path:
    """three.js (the npm package, pinned) in a cache folder: installed by ``npm install`` once,
    reused after. ``DIFFCAP_THREEJS_CACHE`` picks the folder (default ~/.cache/diffcap-tests)."""
    _need_browser()  # no download for a test that cannot run
    root = Path(os.environ.get("DIFFCAP_THREEJS_CACHE", Path.home() / ".cache" / "diffcap-tests"))
    pkg = root / f"three-{THREE_VERSION}" / "node_modules" / "three"

    def installed() -> bool:
        try:
            version = json.loads((pkg / "package.json").read_text())["version"]
        except (OSError, ValueError, KeyError):
            return False
        return version == THREE_VERSION and (pkg / "examples/jsm/loaders/GLTFLoader.js").is_file()

    if installed():
        return pkg
    npm = shutil.which("npm")
    if npm is None:
        _missing("npm is not installed (needed for three.js)", "DIFFCAP_REQUIRE_NPM")
    staging = root / f".three-{THREE_VERSION}.{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        r = subprocess.run([npm, "install", "--prefix", str(staging), f"three@{THREE_VERSION}", "--no-audit",
                            "--no-fund", "--ignore-scripts", "--no-save", "--no-package-lock"],
                           capture_output=True, text=True, timeout=180)
    except subprocess.TimeoutExpired:
        r = SimpleNamespace(returncode=-1, stderr="npm install timed out after 180 s")
    if r.returncode != 0:
        shutil.rmtree(staging, ignore_errors=True)
        _missing(f"npm install three@{THREE_VERSION} failed (no registry?): {r.stderr.strip()[-300:]}",
                 "DIFFCAP_REQUIRE_NPM")
    final = root / f"three-{THREE_VERSION}"
    shutil.rmtree(final, ignore_errors=True)
    os.replace(staging, final)  # whole or not at all: an interrupted install is not reused
    assert installed()
    return pkg


def _need_browser() -> None:
    try:
        from playwright.sync_api import sync_playwright  # noqa: F401
    except ImportError:
        _missing("playwright is not installed", "DIFFCAP_REQUIRE_BROWSER")
    if not (os.path.exists(CHROMIUM) or shutil.which(CHROMIUM)):
        _missing(f"no Chromium at {CHROMIUM}", "DIFFCAP_REQUIRE_BROWSER")


PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>glTF check</title>
<style>html, body { margin: 0; background: #ffffff; overflow: hidden; }</style>
<script type="importmap">
{"imports": {"three": "./three/build/three.module.js", "three/addons/": "./three/examples/jsm/"}}
</script></head>
<body><script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
const q = new URLSearchParams(location.search);
try {
  const gltf = await new GLTFLoader().loadAsync(q.get("file"));
  const root = gltf.scene, clip = gltf.animations[0];
  const mixer = new THREE.AnimationMixer(root);
  mixer.clipAction(clip).play();
  mixer.setTime(parseFloat(q.get("t")));
  root.updateMatrixWorld(true);
  const bones = [], skinned = [];
  root.traverse(o => { if (o.isBone) bones.push(o); if (o.isSkinnedMesh) skinned.push(o); });
  const world = o => o.getWorldPosition(new THREE.Vector3());

  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xffffff);
  scene.add(root, new THREE.HemisphereLight(0xffffff, 0x404040, 3));
  const helper = new THREE.SkeletonHelper(root);
  helper.material.depthTest = false;
  scene.add(helper);
  const ball = new THREE.SphereGeometry(0.03, 16, 8);
  const red = new THREE.MeshBasicMaterial({ color: 0xd02020, depthTest: false });
  for (const b of bones) { const s = new THREE.Mesh(ball, red); s.position.copy(world(b)); scene.add(s); }
  const box = new THREE.Box3();
  for (const b of bones) box.expandByPoint(world(b));
  const centre = box.getCenter(new THREE.Vector3()), size = box.getSize(new THREE.Vector3());
  const camera = new THREE.PerspectiveCamera(35, innerWidth / innerHeight, 0.01, 100);
  const dist = 1.4 * Math.max(size.x, size.y, size.z, 0.5) / (2 * Math.tan(THREE.MathUtils.degToRad(17.5)));
  camera.position.set(centre.x + 0.35 * dist, centre.y + 0.1 * dist, centre.z + dist);
  camera.lookAt(centre);
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setSize(innerWidth, innerHeight);
  document.body.appendChild(renderer.domElement);
  renderer.render(scene, camera);

  const ids = (q.get("v") || "").split(",").filter(s => s).map(Number);
  window.gltfResult = {
    bones: bones.map(b => ({ name: b.name, p: world(b).toArray() })),
    duration: clip.duration, tracks: clip.tracks.length, skinned: skinned.length,
    skinBones: skinned.map(m => m.skeleton.bones.length),
    verts: skinned.length ? ids.map(i => skinned[0].getVertexPosition(i, new THREE.Vector3()).toArray()) : [],
    webgl2: renderer.capabilities.isWebGL2,
  };
} catch (e) {
  window.gltfError = String((e && e.stack) || e);
}
</script></body></html>
"""


class _Quiet(http.server.SimpleHTTPRequestHandler):
    extensions_map = {".js": "text/javascript", ".html": "text/html", ".glb": "model/gltf-binary",
                      ".gltf": "model/gltf+json", ".json": "application/json"}

    def log_message(self, *args) -> None:
        pass


@contextmanager
def _serve(folder: Path):
    handler = functools.partial(_Quiet, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(10)


def _ink(png: bytes, background=(255, 255, 255), tol: int = 30) -> int:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(img - np.array(background)).max(axis=-1) > tol).sum())


def test_threejs_in_chromium_loads_the_glb_and_poses_it_as_the_capture(threejs, tmp_path):
    _need_browser()
    from playwright.sync_api import sync_playwright

    smpl = SmplModel.from_arrays(_small_smpl(sparse=True))
    cap = _capture(offsets=smpl.shape_offsets().offsets, shake=0.1)  # a person on the screenshot
    n = cap.local_rot.shape[0]
    site = tmp_path / "site"
    site.mkdir()
    (site / "three").symlink_to(threejs, target_is_directory=True)
    (site / "index.html").write_text(PAGE)
    write_capture(site / "skeleton.glb", cap, {}, cap.offsets)
    write_capture(site / "body.glb", cap, {}, cap.offsets, smpl=smpl)
    frame, vids = 37, [0, 5, 23, 150, 431, 599]
    shot_dir = Path(os.environ.get("DIFFCAP_GLTF_SHOTS", tmp_path))
    results, errors = {}, []
    with _serve(site) as base, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 480, "height": 640})
            page.on("pageerror", lambda e: errors.append(str(e)))
            for name in ("skeleton", "body"):
                query = f"file={name}.glb&t={frame / cap.fps}&v={','.join(map(str, vids))}"
                page.goto(f"{base}/index.html?{query}")
                page.wait_for_function("window.gltfResult || window.gltfError", timeout=30000)
                assert page.evaluate("window.gltfError || null") is None, page.evaluate("window.gltfError")
                results[name] = page.evaluate("window.gltfResult")
                shot = page.screenshot()
                (shot_dir / f"gltf_{name}.png").write_bytes(shot)
                results[name]["ink"] = _ink(shot)
        finally:
            browser.close()
    assert not errors, errors
    for name, res in results.items():
        by_name = {b["name"]: b["p"] for b in res["bones"]}  # three.js lists them depth first
        assert len(res["bones"]) == NUM_JOINTS and sorted(by_name) == sorted(JOINT_NAMES), name
        assert res["duration"] == pytest.approx((n - 1) / cap.fps, abs=1e-6)
        assert res["tracks"] == NUM_JOINTS + 1
        got = np.array([by_name[j] for j in JOINT_NAMES])
        err = np.linalg.norm(got - cap.joints[frame].numpy(), axis=1).max()
        print(f"three.js {name}: {len(res['bones'])} bones, duration {res['duration']:.4f} s, "
              f"max joint error {err / MM:.4f} mm, {res['ink']} drawn pixels")
        assert err < MM, (name, err)
        assert res["ink"] > 1500, f"{name}: the screenshot is nearly blank ({res['ink']} drawn pixels)"
    assert results["skeleton"]["skinned"] == 0
    assert results["body"]["skinned"] == 1 and results["body"]["skinBones"] == [NUM_JOINTS]
    _, want = smpl.forward(cap.local_rot[frame : frame + 1], pelvis=cap.trans[frame : frame + 1])
    verr = np.linalg.norm(np.array(results["body"]["verts"]) - want[0, vids].numpy(), axis=1).max()
    print(f"three.js body: max skinned vertex error {verr / MM:.4f} mm")
    assert verr < MM
    assert results["body"]["ink"] > results["skeleton"]["ink"]
