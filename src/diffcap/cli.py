"""The ``diffcap`` command line. Each subcommand's ``--help`` gives defaults and units.

Every option is a field of a typed dataclass (:mod:`diffcap.cliargs`), mostly the library's own
configs; each command adds its options and returns a handler that calls the library. A command's
modules are imported only when it runs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass

from diffcap.cliargs import Opt, add_options, checked, from_args, validated
from diffcap.errors import InputError

COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], Callable]]] = {}
REQUIRED, OPTIONAL = Opt(required=True), Opt(default=None, required=False)


def command(name: str, help: str):
    """Register ``setup(parser) -> handler``: it adds the command's options, returns what runs them."""
    return lambda setup: COMMANDS.setdefault(name, (help, setup))[1]


@dataclass(frozen=True)
class Model:
    checkpoint: str | None = None
    """Checkpoint folder, or a training run folder holding one (default: the shipped model)."""


def _job(p: argparse.ArgumentParser, cls: type, call: Callable, **opts: Opt) -> Callable:
    """The options of dataclass ``cls``; the handler runs ``call`` on it (which says what it did)."""
    add_options(p, cls, **opts)
    return lambda a: call(from_args(cls, a))


def _guidance(text: str) -> float:
    from diffcap.diffusion.ddim import check_guidance
    return check_guidance(float(text))


def _capture_options(p: argparse.ArgumentParser, only: tuple[str, ...] | None = None, **opts: Opt) -> None:
    """``--checkpoint`` and the capture settings (:class:`~diffcap.inference.pipeline.CaptureConfig`)."""
    from diffcap.inference.pipeline import CaptureConfig, parse_body
    add_options(p, Model)
    add_options(p, CaptureConfig, only=only, guidance=Opt(type=checked(_guidance)),
                body=Opt(type=validated(parse_body)), **opts)


@command("synth", "synthesise Recordings (IMU + 2D keypoints + ground truth) from mocap")
def _synth(p):
    from diffcap.data.synthesize import SynthConfig, synthesize_folder
    from diffcap.sensors.conditions import get_condition
    run = _job(p, SynthConfig, synthesize_folder, condition=Opt(type=validated(get_condition)), out=REQUIRED)
    return lambda a: 0 if (written_skipped := run(a))[0] and not written_skipped[1] else 1


@command("preprocess", "turn a dataset folder into training shards")
def _preprocess(p):
    import json

    from diffcap.train.preprocess import PreprocessConfig, preprocess
    run = _job(p, PreprocessConfig, preprocess)

    def report(a):
        s = run(a)
        print(json.dumps(s, indent=2))
        return 1 if s["errors"] else 0  # a bad file: exit 1, every good one still written

    return report


def _train_options(p, only: tuple[str, ...] | None = None, **opts: Opt) -> None:
    """The options of :class:`~diffcap.train.loop.TrainConfig` (``only`` these)."""
    from diffcap.models.config import PRESETS
    from diffcap.sensors.conditions import check_condition_names
    from diffcap.train.loop import TrainConfig
    conditions = checked(lambda s: check_condition_names(n.strip() for n in s.split(",") if n.strip()))
    add_options(p, TrainConfig, only=only, preset=Opt(choices=tuple(PRESETS)), guidance=Opt(type=checked(
        _guidance)), conditions=Opt(type=conditions, metavar="NAME,..."), **opts)


@command("train", "train the JDM, then the PDM on the JDM's estimates")
def _train(p):
    from diffcap.train.loop import TrainConfig
    from diffcap.train.runs import MethodChoice, train_run
    _train_options(p)
    add_options(p, MethodChoice)
    return lambda a: train_run(from_args(TrainConfig, a), from_args(MethodChoice, a))


@command("train-baselines", "train every baseline and ablation: OUT/METHOD/checkpoint")
def _train_baselines(p):
    from diffcap.train.loop import TrainConfig
    from diffcap.train.runs import BaselineSweep, MethodChoice, train_baselines
    _train_options(p, only=("shards", "out", "preset", "batch", "lr", "exclude", "seed", "save_every",
                            "device", "threads"), lr=Opt(default=2e-4))
    add_options(p, BaselineSweep)
    add_options(p, MethodChoice, only=("jdm_from",))
    return lambda a: train_baselines(from_args(TrainConfig, a), from_args(BaselineSweep, a), a.jdm_from)


@command("train-translation", "train the foot-contact / root-velocity network of the root translation")
def _train_translation(p):
    from diffcap.train.translation import TranslationData, TranslationTrainConfig, train_on
    add_options(p, TranslationData)
    add_options(p, TranslationTrainConfig)
    return lambda a: train_on(from_args(TranslationData, a), from_args(TranslationTrainConfig, a))


@command("eval", "metrics of a method on Recordings with ground truth")
def _eval(p):
    from diffcap.data.synthesize import SynthConfig
    from diffcap.eval.jobs import EvalFiles, evaluate_files
    from diffcap.inference.pipeline import CaptureConfig
    from diffcap.sensors.conditions import get_condition
    add_options(p, EvalFiles)
    _capture_options(p, path=Opt(aliases=("--precision",), type=lambda s: "eager" if s == "fp32" else s))
    add_options(p, SynthConfig, skip=("seed", "out"), data=OPTIONAL, format=OPTIONAL,
                condition=Opt(type=validated(get_condition)))
    return lambda a: 1 if evaluate_files(from_args(EvalFiles, a), a.checkpoint, from_args(CaptureConfig, a),
                                         from_args(SynthConfig, a) if a.data and a.format else None
                                         )["failed"] else 0  # some files failed: exit 1, the rest scored


@command("capture", "capture a Recording with the model")
def _capture(p):
    from diffcap.eval.jobs import CaptureFiles, capture_file
    from diffcap.inference.pipeline import CaptureConfig
    add_options(p, CaptureFiles)
    _capture_options(p)
    return lambda a: 0 if capture_file(from_args(CaptureFiles, a), a.checkpoint,
                                       from_args(CaptureConfig, a))["finite"] else 1


@command("demo", "the main job: capture a real motion (shipped CMU clip) with the shipped model")
def _demo(p):
    from diffcap.demo import DemoOptions, run_demo
    from diffcap.inference.pipeline import CaptureConfig
    add_options(p, DemoOptions)
    _capture_options(p, only=("body", "refine", "hinges", "imu_lock", "guidance", "seed", "smooth"))
    return lambda a: run_demo(a.out, a.checkpoint, a.seconds, a.seed, config=from_args(CaptureConfig, a),
                              procedural=a.procedural)


@command("bench", "speed: streaming (realtime) or batched offline capture")
def _bench(p):
    from diffcap.inference.bench import BenchSpec, BenchSweep, bench
    add_options(p, BenchSweep, kind=Opt(positional=True))
    add_options(p, BenchSpec, only=("steps", "jdm_ddim_steps", "guided_steps", "spacing", "jdm_spacing",
                                    "seconds", "threads", "busy", "repeats"))
    return lambda a: bench(from_args(BenchSweep, a), from_args(BenchSpec, a, model="shipped"))


@command("benchmark", "the paper's comparisons (Tables 1-7) as tables and plots")
def _benchmark(p):
    from diffcap.eval.benchmark import BenchmarkConfig, benchmark
    return _job(p, BenchmarkConfig, benchmark)


@command("render", "animate a capture (.npz) as a GIF")
def _render(p):
    from diffcap.eval.plots import RenderConfig, render_capture
    return _job(p, RenderConfig, render_capture, capture=Opt(positional=True))


@command("import-imu", "real IMU streams (torch .pt / .npy, or raw CSV + calibration) -> a Recording")
def _import_imu(p):
    from diffcap.intake.rig import ImportImuConfig, import_recording
    return _job(p, ImportImuConfig, import_recording)


@command("detect", "MediaPipe Pose keypoints of a video or webcam -> .npz")
def _detect(p):
    from diffcap.intake.detect import DetectConfig, detect_to_file
    return _job(p, DetectConfig, detect_to_file)


@command("calibrate", "IMU mountings, IMU world, camera rotation, clock offset")
def _calibrate(p):
    from diffcap.intake.rig import CalibrateConfig, calibrate_takes
    return _job(p, CalibrateConfig, calibrate_takes)


@command("record-imu", "save raw IMU lines arriving over UDP to a CSV (calibration takes)")
def _record_imu(p):
    from diffcap.live.source import RecordImuConfig, record_imu_take
    run = _job(p, RecordImuConfig, record_imu_take)
    return lambda a: 0 if run(a).readings else 1


@command("source", "live source: calibrated UDP IMUs (+ webcam) -> serve")
def _source(p):
    from diffcap.live.source import SourceConfig, bridge
    return _job(p, SourceConfig, bridge)


@command("serve", "live capture server: sensor streams in, poses out (TCP, JSON lines)")
def _serve(p):
    from diffcap.inference.pipeline import CaptureConfig
    from diffcap.live.serve import serve
    from diffcap.live.server import ServerConfig
    add_options(p, ServerConfig, only=("host", "port", "allow_remote", "ws_port", "allowed_origins"),
                allowed_origins=Opt(type=lambda t: tuple(o for o in t.split(",") if o), metavar="O1,O2"))
    _capture_options(p, only=("stride", "path", "seed", "threads", "guidance", "refine", "translation",
                              "translation_checkpoint", "body", "body_proportions", "body_gait", "steps",
                              "jdm_ddim_steps", "guided_steps", "spacing", "jdm_spacing", "smooth", "hinges",
                              "imu_lock"),
                     stride=Opt(default=10))
    return lambda a: serve(from_args(ServerConfig, a, capture=from_args(CaptureConfig, a, mode="stream")),
                           a.checkpoint)


@command("replay", "stream a Recording to a live server as simulated sensors")
def _replay(p):
    from diffcap.live.replay import ReplayConfig, replay_file
    run = _job(p, ReplayConfig, replay_file, recording=Opt(positional=True))
    return lambda a: 1 if run(a).missing else 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command; only ``command``'s options when given, none for "" (the
    modules of the commands left out are not imported)."""
    p = argparse.ArgumentParser(prog="diffcap", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, (help, setup) in COMMANDS.items():
        s = sub.add_parser(name, help=help, description=help,
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        if command in (None, name):
            s.set_defaults(fn=setup(s))
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv[0] if argv and argv[0] in COMMANDS else "").parse_args(argv)
    try:
        rc = args.fn(args)
        return rc if type(rc) is int else 0  # a handler returns its exit status, or its result
    except InputError as e:
        print(f"diffcap {args.command}: error: {e}", file=sys.stderr)
        return 2
