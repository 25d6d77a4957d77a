"""The ``diffcap`` command line. Each subcommand's ``--help`` gives defaults and units."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from diffcap.io.errors import InputError

FORMATS = ("bvh", "amass", "aistpp", "3dpw", "totalcapture")
CONDITION_HELP = "capture condition: clean | noisy[:sigma] | occluded | out-of-view"


def _cmd_synth(a: argparse.Namespace) -> int:
    from diffcap.data.preprocess import list_sources, load_sequences
    from diffcap.data.synthesize import synthesize_recording
    from diffcap.sensors.imu import ImuNoiseModel

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    n_ok, n_bad = 0, 0
    for path in list_sources(a.data, a.format):
        try:
            for stem, seq in load_sequences(path, a.format):
                rec = synthesize_recording(
                    seq, a.condition, seed=a.seed, imu_noise=ImuNoiseModel() if a.imu_noise else None
                )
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
                                    seed=a.seed, workers=a.workers, imu_noise=not a.no_imu_noise))
    print(json.dumps(s, indent=2))
    return 0 if s["errors"] < s["files"] else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffcap", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="synthesise Recordings (IMU + 2D keypoints + ground truth) from mocap",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--data", required=True, help="a source file or a folder (searched recursively)")
    s.add_argument("--format", required=True, choices=FORMATS)
    s.add_argument("--condition", default="clean", help=CONDITION_HELP)
    s.add_argument("--seed", type=int, default=0, help="seed of camera placement and noise")
    s.add_argument("--imu-noise", action="store_true", help="apply the IMU sensor noise model")
    s.add_argument("--out", required=True, help="output folder; one <stem>.npz per sequence")
    s.set_defaults(fn=_cmd_synth)

    s = sub.add_parser("preprocess", help="turn a dataset folder into training shards",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--data", required=True, help="dataset folder (searched recursively)")
    s.add_argument("--format", required=True, choices=FORMATS)
    s.add_argument("--out", required=True, help="shard folder (existing shards are kept: resume)")
    s.add_argument("--variants", type=int, default=2, help="synthetic captures per sequence")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--workers", type=int, default=2, help="parallel processes")
    s.add_argument("--no-imu-noise", action="store_true", help="ideal IMUs (no noise model)")
    s.set_defaults(fn=_cmd_preprocess)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args) or 0)
    except InputError as e:
        print(f"diffcap {args.command}: error: {e}", file=sys.stderr)
        return 2
