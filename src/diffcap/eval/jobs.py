"""The offline jobs on files, each through one :class:`~diffcap.inference.pipeline.Pipeline`:
``diffcap capture`` (a Recording to a capture or BVH file, checked for plausibility) and ``diffcap
eval`` (the metrics of Recordings with ground truth, to a JSON). Each prints what it did.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from diffcap.body.smpl import SmplModel
from diffcap.data.features import has_camera
from diffcap.data.recording import Recording
from diffcap.data.synthesize import SynthConfig, synthesize_sources
from diffcap.errors import InputError
from diffcap.eval.metrics import metrics_summary
from diffcap.eval.plausibility import doubt, doubt_summary, plausibility, plausibility_summary
from diffcap.eval.plots import skeleton_filmstrip
from diffcap.eval.run import evaluate, iter_recordings
from diffcap.inference.body_estimate import body_summary
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.io.export import check_capture_path, check_output_path, write_capture
from diffcap.io.gltf import GLTF_SUFFIXES


@dataclass(frozen=True)
class CaptureFiles:
    """What ``diffcap capture`` reads and writes."""

    inputs: str
    """A Recording .npz."""
    out: str
    """Output .npz (diffcap-capture format), .bvh (Blender) or .glb / .gltf (glTF 2.0: Blender,
    three.js, game engines; ``docs/export.md``)."""
    picture: str | None = None
    """Also write a PNG filmstrip of the capture."""
    smpl: str | None = None
    """Your SMPL model file (.npz/.pkl): a .glb / .gltf output also carries its mesh, skinned."""
    view: Literal["rerun"] | None = None
    """Show the capture in the Rerun viewer (pip install 'diffcap[view]'): skeleton, ground
    truth, camera and keypoints, IMU axes on a timeline. Without a display it saves OUT's name
    with .rrd instead (docs/realtime.md)."""
    view_file: str | None = None
    """Save that view as a Rerun recording (.rrd), to open later with ``rerun FILE.rrd``;
    needs no display."""

    def __post_init__(self) -> None:
        if self.view is not None or self.view_file is not None:
            from diffcap.io.view import check_available

            check_available()  # a missing extra is said before any work
            if self.view_file is not None:
                check_output_path(self.view_file, (".rrd",))
        check_capture_path(self.out)  # before any model loads
        if self.smpl is not None and Path(self.out).suffix.lower() not in GLTF_SUFFIXES:
            raise InputError(self.out, f"--smpl adds a mesh to a {' or '.join(GLTF_SUFFIXES)} output only")
        if self.picture is not None:
            check_output_path(self.picture, (".png", ".jpg", ".pdf", ".svg"))


def capture_file(files: CaptureFiles, checkpoint: str | None, config: CaptureConfig) -> dict:
    """Capture ``files.inputs`` with the checkpoint's pipeline and write ``files.out``: the
    capture npz (meta: the settings applied and the source), or a BVH or glTF (with ``files.smpl``'s
    mesh) on the offsets the capture was built on. Returns the plausibility checks
    (:func:`~diffcap.eval.plausibility.plausibility`)."""
    rec = Recording.load(files.inputs)  # a bad file is refused before the model loads
    smpl = SmplModel.load(files.smpl) if files.smpl else None
    pipe = Pipeline.load(checkpoint, config)
    cap = pipe.capture(rec, where=files.inputs)
    body = pipe.offsets(rec.rest_offsets)[1]
    meta = pipe.applied(camera=has_camera(rec), body=body) | {"source": files.inputs}
    if cap.body is not None:
        meta["body_estimate"] = body_summary(cap.body)
    r = pipe.refine  # summarised as its gate reads it, where the refinement has one
    gated = r is not None and r.unsure_mm > 0
    gate = {"frames": r.unsure_frames, "threshold_mm": r.unsure_mm} if gated else {}
    meta["diffusion_doubt"] = doubt(cap.disagreement_mm, **gate)
    write_capture(files.out, cap, meta, cap.offsets, smpl=smpl)
    checks = plausibility(cap.local_rot, cap.joints, cap.trans, cap.fps)
    print(f"captured {rec.num_frames} frames -> {files.out}\n  {plausibility_summary(checks)}"
          f"\n  {doubt_summary(meta['diffusion_doubt'])}")
    if files.picture:
        Path(files.picture).parent.mkdir(parents=True, exist_ok=True)
        skeleton_filmstrip(cap.joints.numpy(), files.picture, cap.fps, trans=cap.trans.numpy(),
                           title=f"{Path(files.inputs).name} ({pipe.config.method})")
        print(f"  picture -> {files.picture}")
    if files.view is not None or files.view_file is not None:
        _view(files, cap, rec, meta)
    return checks


def _view(files: CaptureFiles, cap, rec: Recording, meta: dict) -> None:
    """``--view rerun`` (spawn the viewer; without a display, save instead) / ``--view-file``."""
    from diffcap.io.view import has_display, show_capture

    spawn = files.view == "rerun" and has_display()
    save = files.view_file
    if files.view == "rerun" and not spawn and save is None:
        save = str(Path(files.out).with_suffix(".rrd"))
        print("  no display for the viewer: saving the view instead")
    show_capture(cap, rec, save=save, spawn=spawn, camera=has_camera(rec), meta=meta,
                 name=Path(files.inputs).stem)
    where = ["the Rerun viewer"] * spawn + [f"{save} (open it with: rerun {save})"] * bool(save)
    print("  view -> " + " and ".join(where))


@dataclass(frozen=True)
class EvalFiles:
    """What ``diffcap eval`` reads (or ``--data``, synthesised) and writes."""

    json: str
    """Output JSON: the metrics' means, the settings applied and per_sequence."""
    inputs: str | None = None
    """Recordings with ground truth: a .npz or a folder of them (or --data, synthesised)."""


def evaluate_files(files: EvalFiles, checkpoint: str | None, config: CaptureConfig,
                   data: SynthConfig | None = None) -> dict:
    """The metrics of the checkpoint's pipeline on ``files.inputs`` (or on ``data`` synthesised),
    written to ``files.json``. A file that cannot be read or scored is reported on stderr, listed
    under ``"failed"`` and left out; the others are still scored (none scored: InputError)."""
    if not (files.inputs or data):
        raise InputError("eval", "give --inputs, or --data with --format (and --condition)")
    pipe = Pipeline.load(checkpoint, config)
    failed: list[InputError] = []

    def skip(e: InputError) -> None:
        failed.append(e)
        print(f"skipped {e}", file=sys.stderr, flush=True)

    recs = iter_recordings(files.inputs, skip) if files.inputs else synthesize_sources(data, skip)
    res = evaluate(pipe, recs, on_error=skip)
    res["failed"] = [{"where": e.where, "problem": e.problem} for e in failed]
    out = Path(files.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"{metrics_summary(res)} -> {out}" + (f"; {len(failed)} failed" if failed else ""))
    return res
