"""Compare two folders of ``diffcap eval --json`` outputs clip by clip: the model card's gate.

For every JSON name both folders hold (e.g. the outputs of ``tools/heldout.sh`` for the shipped
model and for a candidate), prints the set's MPJPE (mm) for each, the paired per-clip
difference (candidate - base: mean +- standard error), PA-MPJPE, jitter, root error (and the
MPJPE of the capture's own skeleton where both runs have it), and
whether the set passes: both runs scored the same clips (two or more), the paired mean is at
most ``--se`` standard errors above zero and the set at most ``--max-worse`` worse. Ends with
the mean over the sets of (candidate / base).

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
    try:
        only = re.compile(args.only) if args.only is not None else None
    except re.error as e:
        print(f"compare_evals: --only {args.only!r}: not a regular expression ({e})", file=sys.stderr)
        return 2
    names = sorted(f.name for f in args.base.glob("*.json") if (args.candidate / f.name).exists()
                   and (only is None or only.search(f.name)))
    if not names:
        print(f"compare_evals: no JSON name in both {args.base} and {args.candidate}", file=sys.stderr)
        return 2
    ratios, failed = [], []
    for n in names:
        try:
            x, y = (json.loads((d / n).read_text()) for d in (args.base, args.candidate))
            mean, se, clips = paired(x, y)
            bm, cm = x["mpjpe_mm"], y["mpjpe_mm"]
            pa, jit = (f"{x[k]:.2f} -> {y[k]:.2f}" for k in ("pa_mpjpe_mm", "jitter"))
            same = {s["name"] for s in x["per_sequence"]} == {s["name"] for s in y["per_sequence"]}
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"compare_evals: {n}: not a diffcap eval JSON ({type(e).__name__}: {e})", file=sys.stderr)
            return 2
        # a set whose runs scored other clips (one failed) cannot pass: its means are not comparable
        ok = same and clips > 1 and mean <= args.se * se and cm <= (1 + args.max_worse) * bm
        ratios.append(cm / bm)
        if not ok:
            failed.append(n)
        has_root = x.get("root_err_m") is not None and y.get("root_err_m") is not None
        root = f"root {x['root_err_m']:.3f} -> {y['root_err_m']:.3f} m" if has_root else ""
        has_own = "own_mpjpe_mm" in x and "own_mpjpe_mm" in y  # since session 30
        own = f"  own skeleton {x['own_mpjpe_mm']:.2f} -> {y['own_mpjpe_mm']:.2f}" if has_own else ""
        why = "" if same else " (the runs scored different clips)"
        print(f"{n[:-5]:28s} {bm:6.2f} -> {cm:6.2f} mm  paired {mean:+.2f} +- {se:.2f} ({clips} clips)  "
              f"PA {pa}  jitter {jit}  {root}{own}  {'passes' if ok else 'FAILS'}{why}")
    print(f"mean ratio (candidate / base) over {len(ratios)} sets: {statistics.fmean(ratios):.4f}; "
          + (f"failing: {', '.join(failed)}" if failed else "every set passes"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
