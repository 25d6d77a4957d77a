"""Weight-space interpolation of a fine-tune with the model it started from (WiSE-FT).

    python tools/interpolate_checkpoints.py FINE_TUNE [FINE_TUNE ...] BASE --alpha 0.5 --out CKPT

Writes ``alpha * FINE_TUNE + (1 - alpha) * BASE`` as a checkpoint folder with BASE's header
(sampler and capture settings). Several fine-tunes of BASE are averaged first, uniformly (a
model soup; ``--alpha 1`` writes the soup itself). All must share the architecture and the normalisation
statistics: fine-tunes made with ``diffcap train --init BASE --init-stats checkpoint``. Options
go before or after all the paths, not between them.
"""

from __future__ import annotations

import argparse

from diffcap.models.checkpoint import checkpoint_dir, interpolate_checkpoints


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fine_tunes", nargs="+", metavar="FINE_TUNE",
                    help="checkpoint folder (or training run folder) of the fine-tune; several: averaged")
    ap.add_argument("base", help="checkpoint folder of the model it was fine-tuned from")
    ap.add_argument("--alpha", type=float, default=0.5, help="weight of the fine-tune (0..1)")
    ap.add_argument("--out", required=True, help="checkpoint folder to write")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at --out")
    args = ap.parse_args()
    tuned = [checkpoint_dir(f) for f in args.fine_tunes]
    out = interpolate_checkpoints(tuned, checkpoint_dir(args.base), args.alpha, args.out,
                                  overwrite=args.overwrite)
    what = args.fine_tunes[0] if len(args.fine_tunes) == 1 else f"mean({', '.join(args.fine_tunes)})"
    print(f"wrote {out} ({args.alpha} of {what}, {1 - args.alpha:g} of {args.base})")


if __name__ == "__main__":
    main()
