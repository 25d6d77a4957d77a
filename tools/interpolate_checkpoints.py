"""Weight-space interpolation of a fine-tune with the model it started from (WiSE-FT).

    python tools/interpolate_checkpoints.py FINE_TUNE [FINE_TUNE ...] BASE --alpha 0.5 --out CKPT

Writes ``alpha * FINE_TUNE + (1 - alpha) * BASE`` as a checkpoint folder with BASE's header
(sampler and capture settings). Several fine-tunes of BASE are averaged first, uniformly (a
model soup; ``--alpha 1`` writes the soup itself). Both must share the architecture and the normalisation
statistics: a fine-tune made with ``diffcap train --init BASE --init-stats checkpoint``.
"""

from __future__ import annotations

import argparse

from diffcap.models.checkpoint import checkpoint_dir, interpolate_checkpoints


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fine_tune", nargs="+",
                    help="checkpoint folder (or training run folder) of the fine-tune; several: averaged")
    ap.add_argument("base", help="checkpoint folder of the model it was fine-tuned from")
    ap.add_argument("--alpha", type=float, default=0.5, help="weight of the fine-tune (0..1)")
    ap.add_argument("--out", required=True, help="checkpoint folder to write")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at --out")
    args = ap.parse_args()
    tuned = [checkpoint_dir(f) for f in args.fine_tune]
    out = interpolate_checkpoints(tuned, checkpoint_dir(args.base), args.alpha, args.out,
                                  overwrite=args.overwrite)
    print(f"wrote {out} ({args.alpha} of {' + '.join(args.fine_tune)}, {1 - args.alpha:g} of {args.base})")


if __name__ == "__main__":
    main()
