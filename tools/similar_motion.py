"""Held-out error of similar motion across sources: issue 14's rig-independence figure.

Groups the clips of ``diffcap eval --json`` outputs by a motion class read from the clip names
(a regular expression each), and prints each class's frame-weighted MPJPE per source and how
much above or below the reference source's it is (the first one given, in %), e.g. ACCAD's
walking against Bandai's:

    python tools/similar_motion.py bandai-1=ev/bn1-77.json accad=ev/accad-female1.json \
        youthful=ev/youthful.json [--class walk=walk --class run='run|dash'] [--joints]

``--joints`` adds each class's five joints of largest error per source (the eval JSON's
``joint_mpjpe_mm`` of each clip, since session 21). A class a source has no clip of is "-".
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

DEFAULT_CLASSES = {"walk": "walk", "run": "run|dash"}
"""Motion classes by clip name (case-insensitive): Bandai's ``walk``, ``walk-back``, ACCAD's
``WalkTurnRight135``...; running: Bandai's ``run`` and ``dash``, ACCAD's ``RunToStand``..."""


def _named(arg: str) -> tuple[str, str]:
    name, sep, value = arg.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {arg!r}")
    return name, value


def class_errors(per_sequence: list[dict], pattern: str) -> dict | None:
    """Frame-weighted MPJPE (mm), clips and frames of the clips whose name matches ``pattern``;
    the per-joint errors too when the clips carry them. None: no clip matches."""
    clips = [s for s in per_sequence if re.search(pattern, s["name"], re.IGNORECASE)]
    if not clips:
        return None
    frames = sum(s["frames"] for s in clips)
    out = {"mpjpe_mm": sum(s["mpjpe_mm"] * s["frames"] for s in clips) / frames,
           "clips": len(clips), "frames": frames}
    if all("joint_mpjpe_mm" in s for s in clips):
        out["joints"] = {j: sum(s["joint_mpjpe_mm"][j] * s["frames"] for s in clips) / frames
                         for j in clips[0]["joint_mpjpe_mm"]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sources", nargs="+", type=_named, metavar="NAME=EVAL.json",
                    help="eval outputs; the first is the reference")
    ap.add_argument("--class", dest="classes", action="append", type=_named, metavar="NAME=REGEX",
                    help=f"a motion class by clip name (default: {DEFAULT_CLASSES})")
    ap.add_argument("--joints", action="store_true", help="also each class's worst joints per source")
    args = ap.parse_args(argv)
    classes = dict(args.classes) if args.classes else DEFAULT_CLASSES
    for cname, pattern in classes.items():
        try:
            re.compile(pattern)
        except re.error as e:
            print(f"similar_motion: --class {cname}={pattern!r}: not a regular expression ({e})",
                  file=sys.stderr)
            return 2
    runs = {}
    for name, path in args.sources:
        if name in runs:
            print(f"similar_motion: the source name {name!r} is given twice", file=sys.stderr)
            return 2
        try:
            runs[name] = json.loads(Path(path).read_text())["per_sequence"]
            for s in runs[name]:
                float(s["mpjpe_mm"]), int(s["frames"]), str(s["name"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            why = f"{type(e).__name__}: {e}"
            print(f"similar_motion: {path}: not a diffcap eval JSON ({why})", file=sys.stderr)
            return 2
    ref = args.sources[0][0]
    print("| motion | " + " | ".join(runs) + " |")
    print("|---" * (len(runs) + 1) + "|")
    worst = []
    for cname, pattern in classes.items():
        base = class_errors(runs[ref], pattern)
        cells = []
        for name, seqs in runs.items():
            e = class_errors(seqs, pattern)
            if e is None:
                cells.append("-")
                continue
            ratio = f", {e['mpjpe_mm'] / base['mpjpe_mm'] - 1:+.0%}" if base and name != ref else ""
            cells.append(f"{e['mpjpe_mm']:.1f} ({e['clips']} clips{ratio})")
            if args.joints and "joints" in e:
                top = sorted(e["joints"].items(), key=lambda kv: -kv[1])[:5]
                worst.append(f"{cname}, {name}: " + ", ".join(f"{j} {v:.0f}" for j, v in top))
        print(f"| {cname} | " + " | ".join(cells) + " |")
    if worst:
        print("\nworst joints (mm):\n" + "\n".join(worst))
    return 0


if __name__ == "__main__":
    sys.exit(main())
