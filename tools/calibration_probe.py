"""Does a calibration take's body help the same person's other takes? A benchmark command, not a test.

For each stature scale of the clips' skeleton (as ``tools/body_check.py`` makes them), the
calibration clip (the first, by name, whose name holds ``--calib``, case-insensitive; else the
first) is captured with the body estimated and saved as ``diffcap capture`` saves it; every other
clip at that scale is then captured twice, refined, as ``diffcap eval`` scores it (FK with the
true bones): on its own estimate (``--body estimate``) and on the calibration's body (``--body
file:CALIB.npz``). Printed per set and paired per clip: MPJPE, root error and the bones' error;
and the calibration bodies' bones against the truth (mean cm, share within 2 cm). The captures
never read the Recordings' skeleton or truth; the scoring does.

    python tools/calibration_probe.py --data DIR --format bvh --scales 0.85,1,1.15 \\
        --condition clean --imu-noise [--calib walk] [--gait] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from body_check import add_clip_options, scaled_recordings  # noqa: E402

from diffcap.eval.run import evaluate  # noqa: E402
from diffcap.inference.body_estimate import body_summary  # noqa: E402
from diffcap.inference.pipeline import CaptureConfig, Pipeline  # noqa: E402
from diffcap.io.export import write_capture  # noqa: E402


def paired(a: list[float], b: list[float]) -> tuple[float, float, float, float]:
    """Means of ``a`` and ``b``, the mean of b - a and its standard error."""
    d = np.asarray(b) - np.asarray(a)
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")  # one clip: no spread
    return float(np.mean(a)), float(np.mean(b)), float(d.mean()), se


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_clip_options(p)
    p.add_argument("--calib", default="walk", help="the calibration clip: the first whose name holds this")
    p.add_argument("--gait", action="store_true", help="the calibration's body with --body-gait")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    by_scale: dict[float, list] = {}
    for stem, s, rec in scaled_recordings(a):
        by_scale.setdefault(s, []).append((stem, rec))
    own = Pipeline.load(a.checkpoint, CaptureConfig())
    calib_pipe = Pipeline(own.models, CaptureConfig(body_gait=a.gait), name=own.name)
    rows, bodies = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for s, clips in by_scale.items():
            names = [n for n, _ in clips]
            pick = next((n for n in names if a.calib.lower() in n.lower()), names[0])
            rec = dict(clips)[pick]
            cap = calib_pipe.capture(rec.without_truth())
            path = write_capture(Path(tmp) / f"calib-{s}.npz", cap, {"body_estimate": body_summary(cap.body)},
                                 cap.offsets)
            true = torch.from_numpy(rec.rest_offsets).float().norm(dim=-1)[1:]
            err = (cap.offsets.norm(dim=-1)[1:] - true).abs() * 100  # cm
            bodies.append({"scale": s, "calib": pick, "mean_cm": float(err.mean()),
                           "within_2cm": float((err <= 2).float().mean()), "size": cap.body.size,
                           "gait_size": cap.body.gait_size, "camera_size": cap.body.camera_size})
            print(f"x{s:.2f} calibration {pick}: bones mean {err.mean():.2f} cm, "
                  f"{100 * float((err <= 2).float().mean()):.0f} % within 2 cm", flush=True)
            others = [(n, r) for n, r in clips if n != pick]
            if not others:
                print(f"x{s:.2f}: no clip but the calibration's", flush=True)
                continue
            fixed = Pipeline(own.models, CaptureConfig(body=f"file:{path}"), name=own.name)
            res = {k: {q["name"]: q for q in evaluate(pp, others, progress=False)["per_sequence"]}
                   for k, pp in (("own", own), ("calib", fixed))}
            for n, _ in others:
                rows.append({"name": n, "scale": s, **{f"{k}_{m}": res[k][n][m] for k in res
                                                       for m in ("mpjpe_mm", "root_err_m", "bone_err_mm")}})
    if not rows:
        print("no clips to compare", file=sys.stderr)
        return 1
    summary = {"clips": len(rows), "calibrations": bodies}
    print(f"{len(rows)} captures (own estimate -> calibration's body; paired difference ± SE):")
    for m, unit in (("mpjpe_mm", "mm"), ("root_err_m", "m"), ("bone_err_mm", "mm")):
        o, c, d, se = paired([r[f"own_{m}"] for r in rows], [r[f"calib_{m}"] for r in rows])
        summary[m] = {"own": o, "calib": c, "diff": d, "se": se}
        print(f"  {m}: {o:.4g} -> {c:.4g} {unit} ({d:+.3g} ± {se:.2g})")
    if a.json:
        Path(a.json).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
