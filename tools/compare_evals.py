"""Compare two folders of ``diffcap eval --json`` outputs clip by clip: the model card's gate.

For every JSON name both folders hold (e.g. the outputs of ``tools/heldout.sh`` for the shipped
model and for a candidate), prints the set's MPJPE (mm) for each, the paired per-clip
difference (candidate - base: mean +- standard error), PA-MPJPE, jitter and root error, and
whether the set passes: the paired mean at most ``--se`` standard errors above zero and the set
at most ``--max-worse`` worse. Ends with the mean over the sets of (candidate / base).

    python tools/compare_evals.py BASE_DIR CANDIDATE_DIR [--only 'dev\\.'] [--se 2] [--max-worse 0.015]

Exit status 0 when every compared set passes, 1 when one fails, 2 on unreadable input.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from pathlib import Path


def paired(base: dict, cand: dict) -> tuple[float, float, int]:
    """Mean and standard error of the per-clip MPJPE differences (candidate - base, mm) over the
    clips both ran, and how many those are."""
    b = {s["name"]: s["mpjpe_mm"] for s in base["per_sequence"]}
    d = [s["mpjpe_mm"] - b[s["name"]] for s in cand["per_sequence"] if s["name"] in b]
    if not d:
        return float("nan"), float("nan"), 0
    se = statistics.stdev(d) / len(d) ** 0.5 if len(d) > 1 else float("nan")
    return statistics.fmean(d), se, len(d)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", type=Path)
    ap.add_argument("candidate", type=Path)
    ap.add_argument("--only", default=None, help="regex: compare only the JSON names it matches")
    ap.add_argument("--se", type=float, default=2.0, help="standard errors the paired mean may lie above 0")
    ap.add_argument("--max-worse", type=float, default=0.015, help="share a set's MPJPE may grow")
    args = ap.parse_args(argv)
    names = sorted(f.name for f in args.base.glob("*.json") if (args.candidate / f.name).exists()
                   and (args.only is None or re.search(args.only, f.name)))
    if not names:
        print(f"compare_evals: no JSON name in both {args.base} and {args.candidate}", file=sys.stderr)
        return 2
    ratios, failed = [], []
    for n in names:
        try:
            x, y = (json.loads((d / n).read_text()) for d in (args.base, args.candidate))
            mean, se, clips = paired(x, y)
            bm, cm = x["mpjpe_mm"], y["mpjpe_mm"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"compare_evals: {n}: not a diffcap eval JSON ({type(e).__name__}: {e})", file=sys.stderr)
            return 2
        ok = mean <= args.se * se and cm <= (1 + args.max_worse) * bm
        ratios.append(cm / bm)
        if not ok:
            failed.append(n)
        has_root = x.get("root_err_m") is not None and y.get("root_err_m") is not None
        root = f"root {x['root_err_m']:.3f} -> {y['root_err_m']:.3f} m" if has_root else ""
        print(f"{n[:-5]:28s} {bm:6.2f} -> {cm:6.2f} mm  paired {mean:+.2f} +- {se:.2f} ({clips} clips)  "
              f"PA {x['pa_mpjpe_mm']:.2f} -> {y['pa_mpjpe_mm']:.2f}  jitter {x['jitter']:.2f} -> "
              f"{y['jitter']:.2f}  {root}  {'passes' if ok else 'FAILS'}")
    print(f"mean ratio (candidate / base) over {len(ratios)} sets: {statistics.fmean(ratios):.4f}; "
          + (f"failing: {', '.join(failed)}" if failed else "every set passes"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
