"""Write BVH clips played backwards in time: a development set of motions the data has few of
(walking and running backwards, turns the other way) from clips it has many of.

Only the MOTION section changes: its frame lines in reverse order (header, frame count and
frame time kept). Motion played backwards is kinematically a motion (the free accelerations of
the synthesis are a central second difference and do not change sign), which is what
``diffcap train --time-reverse`` trains on.

    python tools/reverse_bvh.py SRC_DIR DST_DIR        # every *.bvh of SRC_DIR, named *_reversed.bvh
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def reversed_bvh(text: str, name: str = "bvh") -> str:
    """The BVH ``text`` with its frames in reverse order; ValueError naming ``name`` when the
    MOTION section is not the header's frame count of lines."""
    lines = text.splitlines()
    try:
        m = next(i for i, line in enumerate(lines) if line.strip() == "MOTION")
        frames = int(lines[m + 1].split(":")[1])
    except (StopIteration, IndexError, ValueError):
        raise ValueError(f"{name}: no 'MOTION' / 'Frames: N' section") from None
    body = [line for line in lines[m + 3:] if line.strip()]
    if len(body) != frames:
        raise ValueError(f"{name}: 'Frames: {frames}' but {len(body)} frame lines")
    return "\n".join(lines[: m + 3] + body[::-1]) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    a = ap.parse_args(argv)
    files = sorted(a.src.glob("*.bvh"))
    if not files:
        print(f"{a.src}: no *.bvh files", file=sys.stderr)
        return 2
    a.dst.mkdir(parents=True, exist_ok=True)
    bad = []
    for f in files:  # a bad file is named and left out; the others are still written
        out = a.dst / f"{f.stem}_reversed.bvh"
        tmp = out.with_suffix(".part")
        try:
            text = reversed_bvh(f.read_text(), str(f))
        except (ValueError, UnicodeDecodeError) as err:
            print(f"skipped: {err}", file=sys.stderr)
            bad.append(f)
            continue
        tmp.write_text(text)
        tmp.replace(out)
    skipped = f", {len(bad)} skipped" if bad else ""
    print(f"wrote {len(files) - len(bad)} reversed clips to {a.dst}{skipped}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
