"""A training campaign's picture: the loss of every stage against optimiser steps, and the
held-out MPJPE of its checkpoints, on one figure.

    python tools/plot_training.py --loss A/loss.jsonl [B/loss.jsonl ...] \
        --heldout LABEL:STEP:EVAL.json [...] [--metric jdm_mpjpe_mm] --out docs/img/training.png

``--loss``: the ``loss.jsonl`` of each run in the campaign's order (``diffcap train`` writes
one line per 50 steps: ``step``, ``stage`` jdm|pdm, ``loss`` the normalised MSE); a run's steps
continue the previous run's, so the x axis counts every optimiser step of the lineage.
``--heldout``: a ``diffcap eval --json`` result and the lineage step of the checkpoint it
scored (the first run starts at 0); points with the same label are joined.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

YLABEL = {"mpjpe_mm": "MPJPE, mm", "jdm_mpjpe_mm": "JDM MPJPE, mm", "pa_mpjpe_mm": "PA-MPJPE, mm"}
"""The right panel's metrics (keys of a ``diffcap eval --json`` summary) and their axis labels."""


def read_losses(paths: list[Path]) -> dict[str, list[tuple[int, float]]]:
    """Stage -> [(lineage step, loss)] over the runs in order."""
    out: dict[str, list[tuple[int, float]]] = defaultdict(list)
    base = 0
    for path in paths:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        for r in rows:
            out[r["stage"]].append((base + int(r["step"]), float(r["loss"])))
        base += max((int(r["step"]) for r in rows), default=0)
    return out


def read_heldout(specs: list[str], metric: str = "mpjpe_mm") -> dict[str, list[tuple[int, float]]]:
    """Label -> [(lineage step, ``metric`` mm)] from LABEL:STEP:EVAL.json."""
    out: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for spec in specs:
        label, step, path = spec.split(":", 2)
        summary = json.loads(Path(path).read_text())
        out[label].append((int(step), float(summary[metric])))
    return {k: sorted(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--loss", nargs="+", type=Path, required=True)
    ap.add_argument("--heldout", nargs="*", default=[])
    ap.add_argument("--title", default="DiffCap training campaign")
    ap.add_argument("--panel", default="held out (clean, body estimated)", help="title of the MPJPE panel")
    ap.add_argument("--metric", default="mpjpe_mm", choices=tuple(YLABEL),
                    help="what the right panel plots (jdm_mpjpe_mm: the JDM's own joints, for a run in its "
                         "JDM stage)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    losses, held = read_losses(a.loss), read_heldout(a.heldout, a.metric)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for stage, pts in losses.items():
        x, y = zip(*pts, strict=True)
        line, = ax.plot(x, y, ".", ms=3, alpha=0.5, label=f"{stage.upper()} (normalised MSE, per 50 steps)")
        k = min(9, len(y))  # running mean over k points, for the trend
        mean = [sum(y[max(0, i - k + 1) : i + 1]) / len(y[max(0, i - k + 1) : i + 1]) for i in range(len(y))]
        ax.plot(x, mean, "-", lw=1.5, color=line.get_color(), label=f"{stage.upper()}, running mean of {k}")
    ax.set(xlabel="optimiser step (lineage)", ylabel="training loss", yscale="log", title="loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    for label, pts in held.items():
        x, y = zip(*pts, strict=True)
        bx.plot(x, y, "o-", label=label)
    bx.set(xlabel="optimiser step (lineage)", ylabel=YLABEL[a.metric], title=a.panel)
    bx.grid(alpha=0.3)
    if held:
        bx.legend(fontsize=8)
    fig.suptitle(a.title)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
