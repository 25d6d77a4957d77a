"""The ``diffcap`` command line. Each subcommand's ``--help`` gives defaults and units."""

from __future__ import annotations

import argparse
import json
import sys
import zlib
from pathlib import Path

from diffcap.errors import InputError

FORMATS = ("bvh", "amass", "aistpp", "3dpw", "totalcapture")
METHOD_NAMES = ("diffcap", "diffcap-no-camera", "imu-only", "vision-only", "robustcap-style",
                "no-diffusion", "one-stage", "both-as-condition", "both-as-sequence")
CONDITION_HELP = "capture condition: clean | noisy[:sigma] | occluded | out-of-view"


def _condition(spec: str) -> str:
    """argparse type of ``--condition``: an unknown name is a usage error, before any work."""
    from diffcap.sensors.conditions import get_condition

    try:
        get_condition(spec)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return spec


def _cmd_synth(a: argparse.Namespace) -> int:
    from diffcap.data.preprocess import list_sources, load_sequences, smpl_model
    from diffcap.data.synthesize import synthesize_recording
    from diffcap.sensors.imu import ImuNoiseModel

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    n_ok, n_bad = 0, 0
    smpl = smpl_model(a.smpl)
    for path in list_sources(a.data, a.format):
        try:
            for stem, seq in load_sequences(path, a.format, smpl, a.joint_map):
                noise = ImuNoiseModel() if a.imu_noise else None
                seed = zlib.crc32(stem.encode()) ^ a.seed  # each sequence its own camera
                rec = synthesize_recording(seq, a.condition, seed=seed, imu_noise=noise, smpl=smpl)
                rec.meta.update(seed=a.seed, sequence_seed=seed)
                rec.save(out / f"{stem}.npz")
                n_ok += 1
                print(f"{out / (stem + '.npz')}: {rec.num_frames} frames, {a.condition}")
        except InputError as e:
            n_bad += 1
            print(f"skipped {e}", file=sys.stderr)
    print(f"wrote {n_ok} recording(s) to {out}" + (f", {n_bad} file(s) skipped" if n_bad else ""))
    return 0 if n_ok else 1


def _cmd_preprocess(a: argparse.Namespace) -> int:
    from diffcap.data.preprocess import PreprocessConfig, preprocess

    s = preprocess(PreprocessConfig(data=a.data, format=a.format, out=a.out, variants=a.variants,
                                    seed=a.seed, workers=a.workers, imu_noise=not a.no_imu_noise,
                                    smpl=a.smpl, joint_map=a.joint_map,
                                    twist_reference=a.twist_reference))
    print(json.dumps(s, indent=2))
    return 0 if s["errors"] < s["files"] else 1


def _load_model(checkpoint: str | None, guidance: float | None = None, refine: bool = True):
    """The checkpoint's model (the shipped one by default); ``guidance`` overrides its sampler's
    classifier-free guidance scale (DiffCap models only); ``refine`` False drops its keypoint
    refinement (:mod:`diffcap.inference.refine`)."""
    from dataclasses import replace

    from diffcap.models.baselines import load_method as load_checkpoint
    from diffcap.models.shipped import shipped_checkpoint
    from diffcap.models.two_stage import TwoStageModel

    path = Path(checkpoint) if checkpoint else shipped_checkpoint()
    if (path / "checkpoint" / "config.json").exists():  # a training run folder
        path = path / "checkpoint"
    try:
        model = load_checkpoint(path)
    except (ValueError, OSError) as e:
        raise InputError(path, f"cannot load checkpoint: {e}") from None
    if guidance is not None:  # already checked by the argparse type
        if not isinstance(model, TwoStageModel):
            raise InputError(path, "--guidance applies to DiffCap models, not to a baseline")
        model.config = replace(model.config, sampler=replace(model.config.sampler, guidance=guidance))
    if not refine and isinstance(model, TwoStageModel):
        model.config = replace(model.config, refine=None)
    return model, str(path)


def _applied_guidance(model, method: str) -> float:
    """The guidance scale a capture with ``method`` used: 1 wherever guidance does not apply."""
    from diffcap.models.two_stage import TwoStageModel

    return model.config.sampler.guidance if isinstance(model, TwoStageModel) and method == "diffcap" else 1.0


def _guidance(text: str) -> float:
    """argparse type of ``--guidance``: a finite scale >= 0."""
    from diffcap.diffusion.ddim import check_guidance

    try:
        return check_guidance(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"guidance must be finite and >= 0, got {text!r}") from None


def _conditions_arg(text: str | None) -> tuple[str, ...] | None:
    """``--conditions clean,occluded`` as a tuple of known capture-condition names."""
    if text is None:
        return None
    from diffcap.sensors.conditions import check_condition_names

    try:
        return check_condition_names(n.strip() for n in text.split(",") if n.strip())
    except ValueError as e:
        raise InputError("--conditions", str(e)) from None


def _cmd_train(a: argparse.Namespace) -> int:
    if a.method != "diffcap":
        from diffcap.train.baselines import train_method

        for flag, value in (("--conditions", a.conditions), ("--guidance", a.guidance)):
            if value is not None:
                raise InputError(flag, f"applies to --method diffcap only, not {a.method}")
        if a.threads:
            import torch

            torch.set_num_threads(a.threads)
        train_method(a.method, a.shards, a.out, steps=a.jdm_steps, batch=a.batch, lr=a.lr,
                     preset=a.preset, exclude=a.exclude, seed=a.seed, jdm_from=a.jdm_from,
                     device=a.device, save_every=a.save_every)
        print(f"checkpoint: {Path(a.out) / 'checkpoint'}")
        return 0
    from diffcap.train.loop import TrainConfig, Trainer

    cfg = TrainConfig(shards=a.shards, out=a.out, preset=a.preset, jdm_steps=a.jdm_steps,
                      pdm_steps=a.pdm_steps, batch=a.batch, lr=a.lr, exclude=a.exclude,
                      seed=a.seed, save_every=a.save_every, device=a.device, threads=a.threads,
                      init=a.init, conditions=_conditions_arg(a.conditions), guidance=a.guidance)
    trainer = Trainer(cfg)
    trainer.run()
    if trainer.rank == 0:
        print(f"checkpoint: {Path(a.out) / 'checkpoint'}")
    return 0


def _cmd_eval(a: argparse.Namespace) -> int:
    from diffcap.eval.run import evaluate, iter_recordings, iter_synthesized

    model, ckpt = _load_model(a.checkpoint, a.guidance, refine=not a.no_refine)
    if a.inputs:
        recs = iter_recordings(a.inputs)
    elif a.data and a.format:
        recs = iter_synthesized(a.data, a.format, a.condition, a.seed, imu_noise=a.imu_noise,
                                twist_reference=a.twist_reference)
    else:
        raise InputError("eval", "give --inputs, or --data with --format (and --condition)")
    from diffcap.inference.offline import bf16_networks

    # bf16: the denoisers' matrix products in bfloat16 (the streaming engine's "bf16" path), to
    # measure what the reduced precision costs in accuracy.
    if a.precision == "int8":
        from diffcap.models.quantize import to_int8

        model = to_int8(model)  # int8 dynamic quantisation of every Linear layer
    with bf16_networks(a.precision == "bf16"):
        res = evaluate(model, recs, a.method, stride=a.stride, seed=a.seed, translation=a.translation)
    res["precision"] = a.precision
    res["checkpoint"] = ckpt
    res["guidance"] = _applied_guidance(model, a.method)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(res, indent=2))
    print(f"{res['method']}: {res['sequences']} sequences, {res['frames']} frames, "
          f"MPJPE {res['mpjpe_mm']:.1f} mm, PA-MPJPE {res['pa_mpjpe_mm']:.1f} mm, "
          f"JDM {res['jdm_mpjpe_mm']:.1f} mm, jitter {res['jitter']:.2f} km/s^3, "
          f"root {res['root_err_m']:.3f} m (1 s drift {res['root_err_1s_m'] or float('nan'):.3f} m), "
          f"foot skate {res['foot_skate_mm']:.1f} mm/frame (truth {res['gt_foot_skate_mm']:.1f}) -> {a.json}")
    return 0


def _cmd_capture(a: argparse.Namespace) -> int:
    import torch

    from diffcap.data.features import has_camera
    from diffcap.data.recording import Recording
    from diffcap.inference.offline import capture
    from diffcap.inference.output import save_capture
    from diffcap.inference.refine import applied_refine

    out = Path(a.out)
    if out.suffix.lower() not in (".npz", ".bvh"):
        raise InputError(out, "output must end in .npz (capture format) or .bvh")
    model, ckpt = _load_model(a.checkpoint, a.guidance, refine=not a.no_refine)
    rec = Recording.load(a.inputs)
    cap = capture(model, rec, a.method, stride=a.stride, seed=a.seed)
    meta = {"model": ckpt, "method": a.method, "stride": a.stride, "source": a.inputs,
            "guidance": _applied_guidance(model, a.method),
            "refine": applied_refine(model, a.method, camera=has_camera(rec))}
    if out.suffix.lower() == ".bvh":
        from diffcap.body.skeleton import Skeleton
        from diffcap.io.export import export_bvh

        offsets = (torch.from_numpy(rec.rest_offsets) if rec.rest_offsets is not None
                   else Skeleton.smpl_neutral().offsets)
        export_bvh(out, cap.local_rot, cap.trans, offsets, cap.fps)
    else:
        save_capture(cap, out, meta)
    from diffcap.eval.plausibility import plausibility

    p = plausibility(cap.local_rot, cap.joints, cap.trans, cap.fps)
    print(f"captured {rec.num_frames} frames -> {out}")
    print(f"  finite: {p['finite']}, joint rotations within limits: {p['within_limits_pct']:.2f} %"
          + (f" (over: {p['violations_pct_by_joint']})" if p["violations_pct_by_joint"] else "")
          + f", jitter {p['jitter_km_s3']:.2f} km/s^3, root moved within {p['trans_extent_m']} m")
    if a.picture:
        from diffcap.eval.plots import skeleton_filmstrip

        skeleton_filmstrip(cap.joints.numpy(), a.picture, cap.fps,
                           title=f"{Path(a.inputs).name} ({a.method})", trans=cap.trans.numpy())
        print(f"  picture -> {a.picture}")
    return 0 if p["finite"] else 1


def _cmd_demo(a: argparse.Namespace) -> int:
    from diffcap.demo import run_demo

    run_demo(a.out, checkpoint=a.checkpoint, seconds=a.seconds, seed=a.seed)
    return 0


def _cmd_bench(a: argparse.Namespace) -> int:
    from diffcap.inference.bench import BenchSpec, run_isolated

    models = [a.preset] if a.preset else ["shipped", "paper"]
    strides = [a.stride] if a.stride else ([10, 30] if a.kind == "realtime" else [30])
    paths = [a.path] if a.path else (["eager", "fast", "int8"] if a.kind == "realtime" else ["eager"])
    specs = [BenchSpec(model=m, stride=s, steps=a.steps, path=p, seconds=a.seconds, threads=a.threads)
             for m in models for s in strides for p in paths]
    rows = run_isolated(a.kind, specs)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(rows, indent=2))
        print(f"wrote {a.json}")
    return 0


def _cmd_import_imu(a: argparse.Namespace) -> int:
    if a.raw:
        from diffcap.live.rig import recording_from_raw

        if a.ori or a.acc or not a.calibration:
            raise InputError("import-imu", "--raw takes --calibration (and --keypoints), not --ori/--acc")
        rec = recording_from_raw(a.raw, a.calibration, keypoints=a.keypoints, fps=a.fps,
                                 quat_order=a.quat_order)
    else:
        from diffcap.io.imu_import import import_imu

        if not (a.ori and a.acc):
            raise InputError("import-imu", "give --ori and --acc (calibrated), or --raw with --calibration")
        if a.keypoints:
            raise InputError("--keypoints", "keypoints need a calibrated camera: --raw and --calibration")
        rec = import_imu(a.ori, a.acc, fps=a.fps, acc_unit=a.acc_unit)
    rec.save(a.out)
    valid = rec.imu_valid.mean() * 100
    cam = "no camera" if rec.meta.get("camera") is None else f"keypoints from {rec.meta['keypoints']}"
    print(f"{a.out}: {rec.num_frames} frames at {rec.fps:g} fps, sensors valid {valid:.1f} %, {cam}")
    return 0


def _cmd_calibrate(a: argparse.Namespace) -> int:
    from diffcap.geometry import geodesic_angle
    from diffcap.live.rig import calibrate, save_calibration

    calib = calibrate(a.align, a.pose, acc_format=a.acc_format, quat_order=a.quat_order,
                      pose_kind=a.pose_kind, heading_deg=a.heading, align_sensor=a.align_sensor,
                      camera_align=a.camera_align, jump=a.jump, jump_keypoints=a.jump_keypoints, fps=a.fps)
    save_calibration(calib, a.out, acc_format_name=a.acc_format)
    import torch

    tilt = float(torch.rad2deg(geodesic_angle(calib.R_WI, torch.eye(3))))
    print(f"wrote {a.out}: IMU world -> world {tilt:.1f} deg; acceleration bias (m/s^2) "
          + " ".join(f"{float(b.norm()):.2f}" for b in calib.acc_bias)
          + ("; camera calibrated" if calib.R_CW is not None else "; no camera")
          + ("" if calib.time_offset_s is None
             else f"; video - IMU clock {calib.time_offset_s * 1000:.1f} ms"))
    return 0


def _cmd_record_imu(a: argparse.Namespace) -> int:
    import asyncio

    from diffcap.live.source import record_imu

    print(f"recording raw IMU lines from udp {a.host}:{a.udp} for {a.seconds:g} s ...", file=sys.stderr)
    stats = asyncio.run(record_imu(a.udp, a.out, a.seconds, host=a.host, quat_order=a.quat_order,
                                   arrival_clock=not a.sender_clock))
    print(f"wrote {a.out}: {stats.summary()}")
    return 0 if stats.readings else 1


def _cmd_source(a: argparse.Namespace) -> int:
    import asyncio

    from diffcap.live.detect import parse_intrinsics
    from diffcap.live.replay import parse_address
    from diffcap.live.rig import load_calibration
    from diffcap.live.source import run_source

    calib, _ = load_calibration(a.calibration)
    try:
        server = parse_address(a.server)
    except ValueError as e:
        raise InputError("--server", str(e)) from None
    video = a.video if a.video is not None else (int(a.camera) if a.camera is not None else None)
    K = parse_intrinsics(a.intrinsics) if a.intrinsics else None
    from diffcap.live.source import BridgeStats

    stats = BridgeStats()
    try:
        asyncio.run(run_source(server, a.imu_udp, calib, quat_order=a.quat_order, video=video, K=K,
                               seconds=a.seconds, imu_host=a.imu_host, stats=stats))
    except KeyboardInterrupt:
        pass
    except (ConnectionError, OSError, ValueError) as e:
        raise InputError(a.server, f"source stopped: {e}") from None
    print(stats.summary())
    return 0


def _cmd_benchmark(a: argparse.Namespace) -> int:
    from dataclasses import replace

    from diffcap.eval.benchmark import SUITES, orderings, run_benchmark

    suite = SUITES["quick" if a.quick else a.suite]
    if a.max_sequences:
        suite = replace(suite, max_sequences=a.max_sequences)
    res = run_benchmark(a.data, a.format, a.out, suite=suite, checkpoints=a.checkpoints, seed=a.seed,
                        imu_noise=not a.no_imu_noise)
    for line in orderings(res):
        print(" -", line)
    if res["skipped"]:
        print("skipped:", ", ".join(res["skipped"]))
    print(f"wrote {Path(a.out) / 'results.json'}, {Path(a.out) / 'report.md'}, methods.png, sigma.png "
          f"({len(res['runs'])} runs, {res['seconds']:.0f} s)")
    return 0


def _cmd_train_baselines(a: argparse.Namespace) -> int:
    from diffcap.models.baselines import BASELINE_METHODS
    from diffcap.models.config import PRESETS
    from diffcap.train.baselines import train_method
    from diffcap.train.dataset import ShardDataset

    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    methods = a.methods.split(",") if a.methods else list(BASELINE_METHODS)
    unknown = sorted(set(methods) - set(BASELINE_METHODS))
    if unknown:
        raise InputError("--methods", f"unknown {unknown}; choose from {list(BASELINE_METHODS)}")
    # Loaded once and shared by every method (the windows train_method would load itself).
    data = ShardDataset(a.shards, window=PRESETS[a.preset].window, exclude=a.exclude)
    for m in methods:
        dest = Path(a.out) / m
        if (dest / "checkpoint" / "config.json").exists() and not a.overwrite:
            print(f"{m}: {dest / 'checkpoint'} exists, skipped (--overwrite to retrain)")
            continue
        print(f"{m}: training {a.steps} steps per stage -> {dest}", flush=True)
        train_method(m, a.shards, dest, steps=a.steps, batch=a.batch, lr=a.lr, preset=a.preset,
                     exclude=a.exclude, seed=a.seed, data=data, device=a.device, save_every=a.save_every,
                     jdm_from=a.jdm_from if m == "no-diffusion" else None)
    return 0


def _cmd_train_translation(a: argparse.Namespace) -> int:
    from diffcap.data.preprocess import list_sources, load_sequences
    from diffcap.train.translation import TranslationTrainConfig, shard_sources, train_translation

    if a.shards:
        sources = [Path(s) for s in shard_sources(a.shards, a.exclude)]
        fmt = a.format or "bvh"
    elif a.data and a.format:
        sources, fmt = list_sources(a.data, a.format), a.format
    else:
        raise InputError("train-translation", "give --shards (their source motions), or --data with --format")
    if a.limit:
        sources = sources[: a.limit]
    print(f"train-translation: {len(sources)} source files -> {a.out}", flush=True)

    def sequences():
        for path in sources:
            if not path.exists():
                raise InputError(path, "source motion of a shard is missing")
            yield from load_sequences(path, fmt, twist_reference=a.twist_reference)

    cfg = TranslationTrainConfig(out=a.out, steps=a.steps, batch=a.batch, window=a.window, lr=a.lr,
                                 seed=a.seed, hidden=a.hidden, layers=a.layers, threads=a.threads or None)
    res = train_translation(cfg, sequences())
    print(f"{res['clips']} clips, {res['frames']} frames, loss {res['first_loss']:.3f} -> "
          f"{res['last_loss']:.3f} in {res['seconds']:.0f} s -> {a.out}")
    return 0


def _cmd_detect(a: argparse.Namespace) -> int:
    from diffcap.live.detect import detect_video, parse_intrinsics

    K = parse_intrinsics(a.intrinsics) if a.intrinsics else None
    src = a.video if a.video is not None else int(a.camera)
    track = detect_video(src, K=K, max_frames=a.max_frames)
    track.save(a.out)
    conf = track.kp2d[..., 2]
    found = float((conf.max(1) > 0).mean() * 100)
    w, h = track.image_size
    print(f"wrote {a.out}: {len(conf)} frames at {track.fps:g} fps, {w}x{h}, "
          f"person found in {found:.1f} % of frames, mean confidence {float(conf.mean()):.2f}")
    return 0


def _cmd_render(a: argparse.Namespace) -> int:
    import numpy as np

    from diffcap.eval.plots import skeleton_animation

    try:
        with np.load(a.capture, allow_pickle=False) as z:
            if str(z["format"]) != "diffcap-capture":
                raise InputError(a.capture, "not a diffcap-capture file")
            joints, fps = z["joints"], float(z["fps"])
    except (OSError, KeyError, ValueError) as e:
        raise InputError(a.capture, f"cannot read capture ({e})") from None
    out = skeleton_animation({Path(a.capture).stem: joints}, None, a.out, fps=fps, every=a.every)
    print(f"wrote {out}")
    return 0


def _cmd_serve(a: argparse.Namespace) -> int:
    import asyncio
    import logging

    from diffcap.live.server import LiveServer, ServerConfig, check_host
    from diffcap.models.two_stage import TwoStageModel

    try:  # before the model loads: a refused address costs nothing
        check_host(a.host, a.allow_remote)
    except ValueError as e:
        raise InputError("--host", str(e)) from None
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    model, ckpt = _load_model(a.checkpoint, a.guidance, refine=not a.no_refine)
    if not isinstance(model, TwoStageModel):
        raise InputError(ckpt, "live capture needs a DiffCap model, not a baseline")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    cfg = ServerConfig(host=a.host, port=a.port, allow_remote=a.allow_remote, ws_port=a.ws_port,
                       stride=a.stride, path=a.path, seed=a.seed)
    try:
        server = LiveServer(model, cfg, model_name=ckpt)
    except ValueError as e:
        raise InputError("serve", str(e)) from None
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        pass
    except (OSError, RuntimeError) as e:
        raise InputError(f"{a.host}:{a.port}", str(e)) from None
    return 0


def _cmd_replay(a: argparse.Namespace) -> int:
    import asyncio

    import numpy as np

    from diffcap.data.recording import Recording
    from diffcap.inference.output import save_capture
    from diffcap.live.replay import ReplayError, parse_address, replay, to_capture

    try:
        host, port = parse_address(a.server)
        speed = None if a.speed == "max" else float(a.speed)
        if speed is not None and not speed > 0:
            raise ValueError(f"--speed must be positive or 'max', got {a.speed}")
    except ValueError as e:
        raise InputError("--server/--speed", str(e)) from None
    rec = Recording.load(a.recording)
    try:
        res = asyncio.run(replay(rec, host, port, speed=speed, use_camera=a.method == "diffcap",
                                 name=Path(a.recording).stem))
    except (OSError, ValueError, ReplayError, asyncio.TimeoutError) as e:
        raise InputError(a.server, f"replay failed: {e or type(e).__name__}") from None
    lat = res.latency_s
    print(f"{len(res.poses)}/{res.frames_sent} poses back, server stride {res.server.get('stride')}"
          + (f", latency mean {np.mean(lat):.3f} s, max {np.max(lat):.3f} s" if lat else ""))
    if a.out and res.poses:
        cap, ts = to_capture(res.poses)
        meta = {"model": res.server.get("model", ""), "method": a.method, "mode": "live-replay",
                "stride": res.server.get("stride"), "server": a.server, "speed": a.speed,
                "source": a.recording, "missing_frames": res.missing}
        save_capture(cap, a.out, meta, timestamp=ts)
        print(f"wrote {a.out}")
    return 0 if not res.missing else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffcap", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="synthesise Recordings (IMU + 2D keypoints + ground truth) from mocap",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--data", required=True, help="a source file or a folder (searched recursively)")
    s.add_argument("--format", required=True, choices=FORMATS)
    s.add_argument("--condition", default="clean", type=_condition, help=CONDITION_HELP)
    s.add_argument("--seed", type=int, default=0, help="seed of camera placement and noise")
    s.add_argument("--imu-noise", action="store_true", help="apply the IMU sensor noise model")
    s.add_argument("--out", required=True, help="output folder; one <stem>.npz per sequence")

    s.add_argument("--smpl", default=None, help="your SMPL model file (.npz/.pkl) for SMPL datasets")
    s.add_argument("--joint-map", default=None, help="JSON map SMPL joint -> BVH joint (see README)")
    s.set_defaults(fn=_cmd_synth)

    s = sub.add_parser("preprocess", help="turn a dataset folder into training shards",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--data", required=True, help="dataset folder (searched recursively) or archive "
                   "(.tar.xz/.tar.gz/.zip, unpacked into OUT/_source)")
    s.add_argument("--format", required=True, choices=FORMATS)
    s.add_argument("--out", required=True, help="shard folder (existing shards are kept: resume)")
    s.add_argument("--variants", type=int, default=2, help="synthetic captures per sequence")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--workers", type=int, default=2, help="parallel processes")
    s.add_argument("--no-imu-noise", action="store_true", help="ideal IMUs (no noise model)")
    s.add_argument("--smpl", default=None, help="your SMPL model file (.npz/.pkl) for SMPL datasets")
    s.add_argument("--joint-map", default=None, help="JSON map SMPL joint -> BVH joint (see README)")
    s.add_argument("--twist-reference", default=None, choices=("frame0", "rest"),
                   help="BVH bone-twist rule (default frame0, as the shipped model; rest: per rig)")
    s.set_defaults(fn=_cmd_preprocess)

    s = sub.add_parser("train", help="train the JDM, then the PDM on the JDM's estimates",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--shards", required=True, help="folder written by diffcap preprocess")
    s.add_argument("--out", required=True, help="checkpoint folder (resumes if it holds train_state.pt)")
    s.add_argument("--preset", default="small", choices=("paper", "small", "tiny"))
    trainable = tuple(m for m in METHOD_NAMES if m != "diffcap-no-camera")
    s.add_argument("--method", default="diffcap", choices=trainable,
                   help="diffcap, or a baseline / ablation (trained for --jdm-steps per stage)")
    s.add_argument("--init", default=None,
                   help="fine-tune: start from this checkpoint (weights, normalisation), not --preset")
    s.add_argument("--jdm-from", default=None, help="baselines: reuse (frozen) the JDM of this checkpoint")
    s.add_argument("--jdm-steps", type=int, default=20000)
    s.add_argument("--pdm-steps", type=int, default=20000)
    s.add_argument("--batch", type=int, default=64, help="windows of 60 frames per step")
    s.add_argument("--lr", type=float, default=1e-4, help="AdamW learning rate")
    s.add_argument("--exclude", default=None, help="regex of shard names to hold out")
    s.add_argument("--conditions", default=None,
                   help="comma list: train only on shard variants of these capture conditions "
                   "(e.g. clean,occluded,out-of-view leaves out the large-noise 'noisy' ones)")
    s.add_argument("--guidance", type=_guidance, default=None,
                   help="classifier-free guidance scale saved with the model; the PDM trains on "
                   "JDM joints sampled with it (default: keep the model's, 1 for a new one)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--save-every", type=int, default=1000, help="steps between checkpoints")
    s.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    s.add_argument("--threads", type=int, default=0, help="CPU threads (0: torch default)")
    s.set_defaults(fn=_cmd_train)

    s = sub.add_parser("eval", help="metrics of a method on Recordings with ground truth",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped model)")
    s.add_argument("--inputs", default=None, help="a Recording .npz or a folder of them")
    s.add_argument("--data", default=None, help="or: a dataset file/folder, synthesised on the fly")
    s.add_argument("--format", default=None, choices=FORMATS)
    s.add_argument("--condition", default="clean", type=_condition, help=CONDITION_HELP)
    s.add_argument("--imu-noise", action="store_true", help="with --data: apply the IMU noise model")
    s.add_argument("--twist-reference", default=None, choices=("frame0", "rest"),
                   help="BVH bone-twist rule (default frame0, as the shipped model; rest: per rig)")
    s.add_argument("--method", default="diffcap", choices=METHOD_NAMES,
                   help="diffcap, diffcap-no-camera (same model, camera dropped) or a baseline / "
                   "ablation; the checkpoint must hold that method's model")
    s.add_argument("--stride", type=int, default=30, help="sliding-window step, frames")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--precision", default="fp32", choices=("fp32", "int8", "bf16"), help="network arithmetic")
    s.add_argument("--translation", default="learned", choices=("learned", "heuristic"),
                   help="root motion between camera fixes: the shipped contact/velocity network, or "
                   "the lower foot standing (no network)")
    s.add_argument("--guidance", type=_guidance, default=None,
                   help="classifier-free guidance scale w of the keypoint condition (default: the "
                   "checkpoint's; 1 = plain conditional sampling)")
    s.add_argument("--no-refine", action="store_true",
                   help="skip the keypoint refinement saved with the model (the diffusion output as is)")
    s.add_argument("--json", required=True, help="output JSON")
    s.set_defaults(fn=_cmd_eval)

    s = sub.add_parser("capture", help="capture a Recording with the model",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--inputs", required=True, help="a Recording .npz")
    s.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped model)")
    s.add_argument("--method", default="diffcap", choices=("diffcap", "diffcap-no-camera"))
    s.add_argument("--stride", type=int, default=30, help="sliding-window step, frames")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True, help="output .npz (diffcap-capture format) or .bvh (Blender)")
    s.add_argument("--picture", default=None, help="also write a PNG filmstrip of the capture")
    s.add_argument("--guidance", type=_guidance, default=None,
                   help="classifier-free guidance scale w of the keypoint condition (default: the "
                   "checkpoint's; 1 = plain conditional sampling)")
    s.add_argument("--no-refine", action="store_true",
                   help="skip the keypoint refinement saved with the model (the diffusion output as is)")
    s.set_defaults(fn=_cmd_capture)

    s = sub.add_parser("demo", help="the main job: capture a generated motion with the shipped model",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--out", default="demo_out", help="output folder")
    s.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped model)")
    s.add_argument("--seconds", type=float, default=12.0, help="length of the generated motion")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(fn=_cmd_demo)

    s = sub.add_parser("bench", help="speed: streaming (realtime) or batched offline capture",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("kind", choices=("realtime", "offline"))
    s.add_argument("--preset", default=None,
                   help="'shipped' or paper|small|tiny (random weights); default: shipped and paper")
    s.add_argument("--stride", type=int, default=None, help="frames between windows (default: 10 and 30)")
    s.add_argument("--steps", type=int, default=5, help="DDIM steps")
    s.add_argument("--path", default=None, choices=("eager", "fast", "int8", "bf16"),
                   help="default: eager, fast and int8")
    s.add_argument("--seconds", type=float, default=20.0, help="length of the benchmark stream")
    s.add_argument("--threads", type=int, default=2, help="CPU threads")
    s.add_argument("--json", default=None, help="write the rows as a JSON list")
    s.set_defaults(fn=_cmd_bench)

    s = sub.add_parser("render", help="animate a capture (.npz) as a GIF",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("capture", help="a diffcap-capture .npz")
    s.add_argument("--out", required=True, help="output .gif")
    s.add_argument("--every", type=int, default=4, help="draw every k-th frame")
    s.set_defaults(fn=_cmd_render)

    s = sub.add_parser("import-imu", help="real IMU streams (torch .pt / .npy) -> a camera-less Recording",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--ori", default=None, help="(N, 6, 3, 3) calibrated bone orientations, world (Y up)")
    s.add_argument("--acc", default=None, help="(N, 6, 3) FREE accelerations, world frame")
    s.add_argument("--raw", default=None, help="or: a raw IMU CSV (docs/imu-input.md), with --calibration")
    s.add_argument("--calibration", default=None, help="calibration JSON of diffcap calibrate (for --raw)")
    s.add_argument("--keypoints", default=None, help="diffcap detect output of the same take (--raw)")
    s.add_argument("--quat-order", default="wxyz", choices=("wxyz", "xyzw"),
                   help="of the --raw file (record-imu writes wxyz)")
    s.add_argument("--acc-unit", default="m/s2", choices=("m/s2", "g"))
    s.add_argument("--fps", type=float, default=60.0)
    s.add_argument("--out", required=True, help="output Recording .npz")
    s.set_defaults(fn=_cmd_import_imu)
    s = sub.add_parser("benchmark", help="the paper's comparisons (Tables 1-7) as tables and plots",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--suite", default="paper", choices=("paper", "quick"))
    s.add_argument("--quick", action="store_true", help="the quick suite: 3 sequences, fewer sweep points")
    s.add_argument("--data", required=True, help="held-out motion (folder or file)")
    s.add_argument("--format", required=True, help="bvh | amass | aistpp | 3dpw | totalcapture")
    s.add_argument("--checkpoints", default=None,
                   help="folder of METHOD/checkpoint (train-baselines); diffcap: else the shipped model")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--max-sequences", type=int, default=None, help="use only the first N sequences")
    s.add_argument("--no-imu-noise", action="store_true", help="noise-free synthetic IMUs")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(fn=_cmd_benchmark)

    s = sub.add_parser("train-baselines", help="train every baseline and ablation: OUT/METHOD/checkpoint",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--shards", required=True, help="folder written by diffcap preprocess")
    s.add_argument("--out", required=True, help="one sub-folder per method")
    s.add_argument("--methods", default=None, help="comma-separated subset (default: all)")
    s.add_argument("--steps", type=int, default=3000, help="optimiser steps per stage")
    s.add_argument("--batch", type=int, default=64)
    s.add_argument("--lr", type=float, default=2e-4)
    s.add_argument("--preset", default="small", choices=("paper", "small", "tiny"))
    s.add_argument("--exclude", default=None, help="regex of shard names to hold out")
    s.add_argument("--jdm-from", default=None, help="no-diffusion: reuse this DiffCap checkpoint's JDM")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--save-every", type=int, default=1000)
    s.add_argument("--device", default="auto")
    s.add_argument("--threads", type=int, default=0)
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(fn=_cmd_train_baselines)

    s = sub.add_parser("train-translation",
                       help="train the foot-contact / root-velocity network of the root translation",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--shards", default=None, help="train on the source motions of these shards")
    s.add_argument("--data", default=None, help="or: a dataset folder (with --format)")
    s.add_argument("--format", default=None, choices=FORMATS)
    s.add_argument("--exclude", default=None, help="regex of shard names to hold out (with --shards)")
    s.add_argument("--twist-reference", default=None, choices=("frame0", "rest"), help="BVH bone-twist rule")
    s.add_argument("--out", required=True, help="checkpoint folder to write")
    s.add_argument("--steps", type=int, default=4000)
    s.add_argument("--batch", type=int, default=32)
    s.add_argument("--window", type=int, default=180, help="training window, frames (60 fps)")
    s.add_argument("--lr", type=float, default=1e-3)
    s.add_argument("--hidden", type=int, default=128)
    s.add_argument("--layers", type=int, default=2)
    s.add_argument("--limit", type=int, default=0, help="use only the first N source files (0: all)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--threads", type=int, default=0, help="CPU threads (0: torch default)")
    s.set_defaults(fn=_cmd_train_translation)

    s = sub.add_parser("detect", help="MediaPipe Pose keypoints of a video or webcam -> .npz",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--video", default=None, help="a video file")
    g.add_argument("--camera", default=None, help="a camera index (0 = the first webcam)")
    s.add_argument("--out", required=True, help="output keypoints .npz (diffcap-keypoints)")
    s.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy in pixels (default: a webcam-like guess)")
    s.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    s.set_defaults(fn=_cmd_detect)

    s = sub.add_parser("calibrate", help="IMU mountings, IMU world, camera rotation, clock offset",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--align", required=True, help="raw CSV: one sensor held along the body axes")
    s.add_argument("--pose", required=True, help="raw CSV: six sensors on, standing still in the pose")
    s.add_argument("--pose-kind", default="t", choices=("t", "a"), help="T-pose or A-pose (arms 70 deg down)")
    s.add_argument("--heading", type=float, default=0.0, help="direction faced in the pose, deg about up")
    s.add_argument("--align-sensor", type=int, default=None, help="index of the held sensor")
    s.add_argument("--camera-align", default=None, help="raw CSV: the sensor held along the camera axes")
    s.add_argument("--jump", default=None, help="raw CSV of a jump in view (clock offset)")
    s.add_argument("--jump-keypoints", default=None, help="diffcap detect output of the jump's video")
    s.add_argument("--acc-format", default="free", help="see docs/imu-input.md (free, noitom, ...)")
    s.add_argument("--quat-order", default="wxyz", choices=("wxyz", "xyzw"),
                   help="of the calibration CSVs (record-imu writes wxyz)")
    s.add_argument("--fps", type=float, default=60.0)
    s.add_argument("--out", required=True, help="calibration JSON")
    s.set_defaults(fn=_cmd_calibrate)

    s = sub.add_parser("record-imu", help="save raw IMU lines arriving over UDP to a CSV (calibration takes)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--udp", type=int, required=True, help="UDP port the IMU bridge sends to")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on")
    s.add_argument("--seconds", type=float, required=True)
    s.add_argument("--quat-order", default="wxyz", choices=("wxyz", "xyzw"), help="of the incoming lines")
    s.add_argument("--sender-clock", action="store_true", help="keep the sender's timestamps, not arrival")
    s.add_argument("--out", required=True, help="raw CSV (w-first quaternions)")
    s.set_defaults(fn=_cmd_record_imu)

    s = sub.add_parser("source", help="live source: calibrated UDP IMUs (+ webcam) -> serve",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--server", default="127.0.0.1:8765", help="HOST:PORT of diffcap serve")
    s.add_argument("--imu-udp", type=int, required=True, help="UDP port the IMU bridge sends raw lines to")
    s.add_argument("--imu-host", default="127.0.0.1", help="address to listen on for IMU lines")
    s.add_argument("--calibration", required=True, help="JSON of diffcap calibrate")
    s.add_argument("--quat-order", default="wxyz", choices=("wxyz", "xyzw"), help="of the incoming UDP lines")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--camera", default=None, help="webcam index for keypoints (omit: IMU only)")
    g.add_argument("--video", default=None, help="or a video file played as the camera")
    s.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy pixels (default: a webcam-like guess)")
    s.add_argument("--seconds", type=float, default=None, help="stop after this long (default: Ctrl-C)")
    s.set_defaults(fn=_cmd_source)

    s = sub.add_parser("serve", help="live capture server: sensor streams in, poses out (TCP, JSON lines)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--host", default="127.0.0.1", help="bind address; non-loopback needs --allow-remote")
    s.add_argument("--port", type=int, default=8765, help="TCP port (0: any free port)")
    s.add_argument("--allow-remote", action="store_true",
                   help="allow a non-loopback --host (the protocol has no authentication or encryption)")
    s.add_argument("--ws-port", type=int, default=None,
                   help="also serve WebSocket on this port (needs the 'websockets' package), "
                        "and the browser viewer at http://HOST:WS_PORT/")
    s.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped model)")
    s.add_argument("--stride", type=int, default=10,
                   help="frames between model runs; latency 2*stride-1 frames (0.32 s at 10)")
    s.add_argument("--path", default="eager", choices=("eager", "fast", "int8", "bf16"),
                   help="PyTorch fp32, ONNX Runtime, int8 or bf16 (docs/realtime.md)")
    s.add_argument("--seed", type=int, default=0, help="seed of the DDIM noise")
    s.add_argument("--threads", type=int, default=0, help="CPU threads (0: torch default)")
    s.add_argument("--guidance", type=_guidance, default=None,
                   help="classifier-free guidance scale (default: the checkpoint's; 1 halves the "
                   "JDM's work)")
    s.add_argument("--no-refine", action="store_true",
                   help="skip the keypoint refinement saved with the model (the diffusion output as is)")
    s.set_defaults(fn=_cmd_serve)

    s = sub.add_parser("replay", help="stream a Recording to a live server as simulated sensors",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("recording", help="a Recording .npz")
    s.add_argument("--server", default="127.0.0.1:8765", help="HOST:PORT of diffcap serve")
    s.add_argument("--speed", default="1", help="1 = real time, 2 = twice as fast, max = as fast as served")
    s.add_argument("--method", default="diffcap", choices=("diffcap", "diffcap-no-camera"),
                   help="diffcap-no-camera: the server ignores the keypoints (IMU only)")
    s.add_argument("--out", default=None, help="save the poses (.npz, diffcap-capture format)")
    s.set_defaults(fn=_cmd_replay)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args) or 0)
    except InputError as e:
        print(f"diffcap {args.command}: error: {e}", file=sys.stderr)
        return 2
