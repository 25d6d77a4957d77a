"""``diffcap benchmark --suite paper``: the paper's comparisons (Tables 1-7) on the user's data.

Every method runs on the same synthetic captures of the same held-out motions (each sequence its
own camera, condition draw and IMU noise, as ``diffcap eval``). The paper's datasets map onto
our capture conditions: AIST++ (in view) -> ``clean``, 3DPW-OCC -> ``occluded``, TotalCapture
(often out of view) -> ``out-of-view``. Tables:

1. all methods x {clean, occluded, out-of-view}
2. two-stage (DiffCap) vs one-stage           x {clean, occluded}
3. input design: DiffCap vs both-as-condition vs both-as-sequence x {clean, occluded}
4. DDIM steps 1 / 5 / 10 (DiffCap)            x {clean, occluded}
5. diffusion vs regression (no-diffusion)     x {clean, occluded}
6. sliding step 10 / 20 / 30 (DiffCap)        x {clean, occluded}
7. keypoint noise sigma (Z = 1 plane, confidence kept) for DiffCap and robustcap-style, clean

DiffCap runs as the diffusion models alone (``--no-refine``) in every table, so that the
ablations compare models; the keypoint refinement the shipped model applies after sampling
(:mod:`diffcap.inference.refine`) is an extra row of Tables 1 and 7, "diffcap + refinement".

Writes ``results.json`` (every run with its settings and metrics), ``report.md`` (the tables,
plus the paper's orderings checked on the numbers) and PNG plots. Methods without a checkpoint
are listed as skipped with the command that trains them.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from diffcap.errors import InputError
from diffcap.eval.run import evaluate, iter_synthesized
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.inference.refine import RefineConfig
from diffcap.inference.sliding import OFFLINE_STRIDE
from diffcap.io.formats import FORMATS

MAIN_METHODS = ("diffcap", "diffcap-no-camera", "imu-only", "vision-only", "robustcap-style")
ABLATIONS = ("one-stage", "both-as-condition", "both-as-sequence", "no-diffusion")
CONDITIONS = ("clean", "occluded", "out-of-view")
PAPER_NAME = {
    "clean": "clean (AIST++-like)",
    "occluded": "occluded (3DPW-OCC-like)",
    "out-of-view": "out-of-view (TotalCapture-like)",
}


@dataclass(frozen=True)
class Suite:
    methods: tuple[str, ...] = MAIN_METHODS + ABLATIONS
    conditions: tuple[str, ...] = CONDITIONS
    ablation_conditions: tuple[str, ...] = ("clean", "occluded")
    steps: tuple[int, ...] = (1, 5, 10)
    strides: tuple[int, ...] = (10, 20, 30)
    sigmas: tuple[float, ...] = (0.0, 0.01, 0.05, 0.1, 0.2)
    sigma_methods: tuple[str, ...] = ("diffcap", "robustcap-style")
    max_sequences: int | None = None


SUITES = {
    "paper": Suite(),
    "quick": Suite(steps=(1, 5), strides=(10, 30), sigmas=(0.0, 0.1), max_sequences=3),
}
SUITE_NAMES: tuple[str, ...] = tuple(SUITES)


@dataclass(frozen=True)
class BenchmarkConfig:
    """``diffcap benchmark``: a suite of comparisons on the user's held-out motions."""

    data: str
    """Held-out motion (folder or file)."""
    format: Literal[FORMATS]  # type: ignore[valid-type]
    """The dataset format of the source files."""
    out: str
    """Output folder: results.json, report.md, methods.png, sigma.png."""
    suite: Literal[SUITE_NAMES] = "paper"  # type: ignore[valid-type]
    """Which comparisons: the paper's Tables 1-7, or a quick subset."""
    quick: bool = False
    """The quick suite: 3 sequences, fewer sweep points (as --suite quick)."""
    checkpoints: str | None = None
    """Folder of METHOD/checkpoint (train-baselines); diffcap: else the shipped model."""
    max_sequences: int | None = None
    """Use only the first N sequences."""
    imu_noise: bool = True
    """Apply the IMU sensor noise model (False: noise-free synthetic IMUs)."""
    seed: int = 0
    """Seed of the synthetic captures and of the DDIM noise."""


@dataclass
class Run:
    table: str
    method: str
    condition: str
    steps: int = 5
    stride: int = OFFLINE_STRIDE
    refine: bool = False
    """DiffCap with the keypoint refinement after sampling (else the diffusion output as is)."""
    metrics: dict = field(default_factory=dict)


def find_checkpoints(root: str | Path | None, methods) -> tuple[dict, dict]:
    """{method: checkpoint folder} under ``root`` (``ROOT/METHOD`` or ``ROOT/METHOD/checkpoint``);
    ``diffcap`` falls back to the shipped model. Also {method: why it is missing}."""
    from diffcap.models.shipped import shipped_checkpoint

    found, missing = {}, {}
    for m in methods:
        if m == "diffcap-no-camera":
            continue  # the DiffCap model with its condition dropped
        cands = [] if root is None else [Path(root) / m / "checkpoint", Path(root) / m]
        hit = next((c for c in cands if (c / "config.json").exists()), None)
        if hit is None and m == "diffcap":
            hit = shipped_checkpoint()
        if hit is None:
            where = f"under {root}/{m}" if root is not None else "(no --checkpoints folder given)"
            missing[m] = f"no checkpoint {where}: train it with diffcap train-baselines"
        else:
            found[m] = hit
    if "diffcap-no-camera" in methods and "diffcap" in found:
        found["diffcap-no-camera"] = found["diffcap"]
    return found, missing


def _recordings(data, fmt, condition, seed, imu_noise, limit):
    recs = list(iter_synthesized(data, fmt, condition, seed, imu_noise=imu_noise))
    if not recs:
        raise InputError(data, f"no {fmt} sequence found")
    return recs[:limit] if limit else recs


def run_benchmark(
    data: str | Path,
    fmt: str,
    out: str | Path,
    suite: Suite | str = "paper",
    checkpoints: str | Path | None = None,
    seed: int = 0,
    imu_noise: bool = True,
    progress: bool = True,
) -> dict:
    from diffcap.models.baselines import load_method

    suite = SUITES[suite] if isinstance(suite, str) else suite
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths, skipped = find_checkpoints(checkpoints, suite.methods)
    models = {m: load_method(p) for m, p in paths.items() if m != "diffcap-no-camera"}
    if "diffcap" in models:
        models["diffcap-no-camera"] = models["diffcap"]
    plan: list[Run] = []
    for m in suite.methods:
        if m in models:
            conds = suite.conditions if m in MAIN_METHODS else suite.ablation_conditions
            plan += [Run("methods", m, c) for c in conds]
    if "diffcap" in models:
        plan += [
            Run("steps", "diffcap", c, steps=k)
            for c in suite.ablation_conditions
            for k in suite.steps  # K = 5 too: the methods table samples as the checkpoint does
        ]
        plan += [
            Run("stride", "diffcap", c, stride=s)
            for c in suite.ablation_conditions
            for s in suite.strides
            if s != 30
        ]
    for m in suite.sigma_methods:
        if m in models:
            plan += [Run("sigma", m, f"noisy:{s:g}") for s in suite.sigmas if s > 0]
    refine_cfg = RefineConfig()
    if "diffcap" in models:
        plan += [Run("methods", "diffcap", c, refine=True) for c in suite.conditions]
        plan += [Run("sigma", "diffcap", f"noisy:{s:g}", refine=True) for s in suite.sigmas if s > 0]
        trained = models["diffcap"].capture_defaults.get("refine")
        refine_cfg = RefineConfig(**trained) if trained else RefineConfig()
    cache: dict[str, list] = {}
    t0 = time.perf_counter()
    for i, r in enumerate(plan):
        if r.condition not in cache:
            cache[r.condition] = _recordings(data, fmt, r.condition, seed, imu_noise, suite.max_sequences)
        has_sampler = hasattr(getattr(models[r.method], "config", None), "sampler")
        # The steps table samples K steps in both models, every JDM step guided, spaced as the
        # paper's; the other tables the checkpoint's own sampling (for DiffCap maybe fewer steps).
        k_rows = r.table == "steps" or (r.steps != 5 and has_sampler)
        # The paper's tables compare the methods as the paper runs them: DiffCap's own
        # post-processing of the sensed bones (imu_lock, hinges; the ablations and baselines have
        # none) is left out, so every row is the networks' output (with the refinement where a row
        # says so).
        capture = CaptureConfig(method=r.method, stride=r.stride, seed=seed, refine=r.refine,
                                imu_lock=False, hinges=False,
                                steps=r.steps if k_rows else None,
                                spacing="official" if k_rows else None,
                                guided_steps=r.steps if k_rows and r.method == "diffcap" else None)
        if progress:
            print(
                f"[{i + 1}/{len(plan)}] {r.table}: {r.method} {r.condition} "
                f"steps {r.steps} stride {r.stride}" + (" + refinement" if r.refine else ""),
                flush=True,
            )
        pipe = Pipeline(models, capture, refine_defaults=refine_cfg)
        res = evaluate(pipe, cache[r.condition], progress=False)
        r.metrics = {k: v for k, v in res.items() if k != "per_sequence"}
    result = {
        "suite": suite.__dict__ | {"methods": list(suite.methods)},
        "data": str(data),
        "format": fmt,
        "seed": seed,
        "imu_noise": imu_noise,
        "checkpoints": {m: str(p) for m, p in paths.items()},
        "skipped": skipped,
        "sequences": {c: len(v) for c, v in cache.items()},
        "seconds": round(time.perf_counter() - t0, 1),
        "runs": [r.__dict__ for r in plan],
    }
    tmp = out / "results.json.part"
    tmp.write_text(json.dumps(result, indent=2, default=float))
    tmp.replace(out / "results.json")
    (out / "report.md").write_text(report_markdown(result))
    plot_results(result, out)
    return result


def benchmark(cfg: BenchmarkConfig) -> dict:
    """:func:`run_benchmark` of ``cfg``, with the orderings found printed."""
    suite = SUITES["quick" if cfg.quick else cfg.suite]
    if cfg.max_sequences:
        suite = replace(suite, max_sequences=cfg.max_sequences)
    res = run_benchmark(cfg.data, cfg.format, cfg.out, suite=suite, checkpoints=cfg.checkpoints,
                        seed=cfg.seed, imu_noise=cfg.imu_noise)
    for line in orderings(res):
        print(" -", line)
    if res["skipped"]:
        print("skipped:", ", ".join(res["skipped"]))
    out = Path(cfg.out)
    print(f"wrote {out / 'results.json'}, {out / 'report.md'}, methods.png, sigma.png "
          f"({len(res['runs'])} runs, {res['seconds']:.0f} s)")
    return res


# -- report ---------------------------------------------------------------------------------


def _get(
    result: dict, table: str, method: str, condition: str, steps: int = 5, stride: int = OFFLINE_STRIDE,
    refine: bool = False,
):
    rows = [r for r in result["runs"]
            if (r["method"], r["condition"], r["steps"], r["stride"], r.get("refine", False))
            == (method, condition, steps, stride, refine)]
    for r in rows:  # the table's own run first; other tables share the methods table's runs,
        if r["table"] == table:  # but the steps table's K = 5 is the paper's, not the checkpoint's
            return r["metrics"]
    for r in rows:
        if table not in ("methods", "steps") and r["table"] == "methods":
            return r["metrics"]
    return None


def _cell(m: dict | None) -> str:
    if m is None:
        return "–"
    s = f"{m['mpjpe_mm']:.1f} / {m['pa_mpjpe_mm']:.1f}"
    return s + (f" / {m['pve_mm']:.1f}" if m.get("pve_mm") is not None else "")


def _table(title: str, rows: list[tuple[str, list]], conds: list[str]) -> str:
    head = "| | " + " | ".join(PAPER_NAME.get(c, c) for c in conds) + " |"
    lines = [f"### {title}", "", "MPJPE / PA-MPJPE (mm)", "", head, "|---" * (len(conds) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(_cell(m) for m in cells) + " |" for name, cells in rows]
    return "\n".join(lines) + "\n"


def _less(a: dict | None, b: dict | None) -> str:
    if a is None or b is None:
        return "not measured"
    return (
        f"{'yes' if a['mpjpe_mm'] < b['mpjpe_mm'] else 'NO'} ({a['mpjpe_mm']:.1f} vs {b['mpjpe_mm']:.1f} mm)"
    )


def orderings(result: dict) -> list[str]:
    """The paper's claims, each checked on the numbers (``yes`` / ``NO`` / not measured)."""
    g = lambda m, c, **k: _get(result, "methods", m, c, **k)  # noqa: E731
    out = []
    for c in result["suite"]["conditions"]:
        others = [m for m in MAIN_METHODS if m != "diffcap" and g(m, c)]
        best = g("diffcap", c)
        if best and others:
            worse = all(best["mpjpe_mm"] <= g(m, c)["mpjpe_mm"] for m in others)
            out.append(
                f"DiffCap best of the main methods under {c}: {'yes' if worse else 'NO'} ("
                + ", ".join(f"{m} {g(m, c)['mpjpe_mm']:.1f}" for m in ["diffcap", *others])
                + " mm)"
            )
    for c in result["suite"]["ablation_conditions"]:
        out.append(f"two-stage better than one-stage under {c}: {_less(g('diffcap', c), g('one-stage', c))}")
        out.append(
            f"diffusion better than regression (no-diffusion) under {c}: "
            f"{_less(g('diffcap', c), g('no-diffusion', c))}"
        )
    occ = "occluded"
    for alt in ("both-as-condition", "both-as-sequence"):
        out.append(
            f"DiffCap's input design better than {alt} under occlusion: "
            f"{_less(g('diffcap', occ), g(alt, occ))}"
        )
    sig = result["suite"]["sigmas"]
    if len(sig) > 1:

        def rise(m, refine=False):
            lo = (g(m, "clean", refine=refine) if sig[0] == 0
                  else _get(result, "sigma", m, f"noisy:{sig[0]:g}", refine=refine))
            hi = _get(result, "sigma", m, f"noisy:{sig[-1]:g}", refine=refine)
            return None if lo is None or hi is None else hi["mpjpe_mm"] - lo["mpjpe_mm"]

        a, b = rise("diffcap"), rise("robustcap-style")
        if a is not None and b is not None:
            out.append(
                f"DiffCap degrades less than robustcap-style as sigma grows to {sig[-1]:g}: "
                f"{'yes' if a < b else 'NO'} (+{a:.1f} vs +{b:.1f} mm)"
            )
        noisy = [(sg, _get(result, "sigma", "diffcap", f"noisy:{sg:g}", refine=True),
                  _get(result, "sigma", "diffcap", f"noisy:{sg:g}")) for sg in sig if sg > 0]
        if noisy and all(r is not None and p is not None for _, r, p in noisy):
            ok = all(r["mpjpe_mm"] <= p["mpjpe_mm"] for _, r, p in noisy)
            out.append(
                "(ours) the refinement never hurts as keypoint noise grows: " + ("yes" if ok else "NO") + " ("
                + ", ".join(f"sigma {sg:g}: {r['mpjpe_mm']:.1f} vs {p['mpjpe_mm']:.1f}" for sg, r, p in noisy)
                + " mm)"
            )
    nocam = g("diffcap-no-camera", "clean")
    for c in result["suite"]["conditions"]:
        ref, plain = g("diffcap", c, refine=True), g("diffcap", c)
        if ref is not None and plain is not None:
            gain = "" if nocam is None else (
                f"; camera gain over diffcap-no-camera (clean {nocam['mpjpe_mm']:.1f} mm): "
                f"{100 * (1 - plain['mpjpe_mm'] / nocam['mpjpe_mm']):+.1f} % diffusion only, "
                f"{100 * (1 - ref['mpjpe_mm'] / nocam['mpjpe_mm']):+.1f} % refined")
            out.append(f"(ours) keypoint refinement under {c}: {_less(ref, plain)}{gain}")
    return out


REFINED = "diffcap + refinement"


def _sigma_curves(suite: dict) -> list[tuple[str, bool]]:
    """(method, refined) of Table 7's columns: the suite's methods, then DiffCap refined."""
    return [(m, False) for m in suite["sigma_methods"]] + [("diffcap", True)]


def report_markdown(result: dict) -> str:
    s = result["suite"]
    conds, abl = list(s["conditions"]), list(s["ablation_conditions"])
    g = lambda m, c, **k: _get(result, "methods", m, c, **k)  # noqa: E731
    parts = [
        "# DiffCap benchmark (paper suite)",
        "",
        f"Data: `{result['data']}` ({result['format']}), sequences per condition: {result['sequences']}, "
        f"IMU noise {'on' if result['imu_noise'] else 'off'}, seed {result['seed']}, "
        f"{result['seconds']:.0f} s. Checkpoints: "
        + ", ".join(f"{m} `{p}`" for m, p in result["checkpoints"].items())
        + ".",
        "",
    ]
    metrics = [r.get("metrics") or {} for r in result["runs"]]
    keypoints = sorted({k for m in metrics for k in m.get("keypoints", [])})
    bodies = sorted({b for m in metrics for b in m.get("body", [])})
    parts += [f"Keypoints: {', '.join(f'`{k}`' for k in keypoints) or 'none'} (every condition but `oracle` "
              f"starts from the detector model, `docs/detector.md`); body the poses were built on: "
              f"{', '.join(f'`{b}`' for b in bodies) or 'none'} (scored with the true bones).", ""]
    if result["skipped"]:
        parts += ["Skipped: " + "; ".join(f"{m} ({why})" for m, why in result["skipped"].items()), ""]
    rows1 = [("diffcap (diffusion only)" if m == "diffcap" else m, [g(m, c) for c in conds])
             for m in MAIN_METHODS]
    rows1.append((REFINED, [g("diffcap", c, refine=True) for c in conds]))
    parts.append(_table("Table 1: comparison", rows1, conds))
    parts.append(
        _table(
            "Table 2: two-stage vs one-stage",
            [
                ("one-stage", [g("one-stage", c) for c in abl]),
                ("two-stage (DiffCap)", [g("diffcap", c) for c in abl]),
            ],
            abl,
        )
    )
    parts.append(
        _table(
            "Table 3: how IMU and keypoints enter the model",
            [(m, [g(m, c) for c in abl]) for m in ("both-as-condition", "both-as-sequence")]
            + [("DiffCap", [g("diffcap", c) for c in abl])],
            abl,
        )
    )
    parts.append(
        _table(
            "Table 4: DDIM steps (DiffCap)",
            [(str(k), [_get(result, "steps", "diffcap", c, steps=k) for c in abl]) for k in s["steps"]],
            abl,
        )
    )
    parts.append(
        _table(
            "Table 5: diffusion vs regression",
            [
                ("w/o diffusion (no-diffusion)", [g("no-diffusion", c) for c in abl]),
                ("DiffCap", [g("diffcap", c) for c in abl]),
            ],
            abl,
        )
    )
    parts.append(
        _table(
            "Table 6: sliding step (DiffCap)",
            [(str(k), [_get(result, "stride", "diffcap", c, stride=k) for c in abl]) for k in s["strides"]],
            abl,
        )
    )
    rows = []
    for sg in s["sigmas"]:
        cells = [
            g(m, "clean", refine=ref) if sg == 0 else _get(result, "sigma", m, f"noisy:{sg:g}", refine=ref)
            for m, ref in _sigma_curves(s)
        ]
        rows.append((f"sigma {sg:g}", cells))
    parts.append(
        _table("Table 7: keypoint noise on the Z = 1 plane (clean otherwise)", rows,
               [REFINED if ref else m for m, ref in _sigma_curves(s)])
    )
    parts += ["## The paper's orderings on these numbers", ""] + [f"- {o}" for o in orderings(result)] + [""]
    parts += [
        "![error per method and condition](methods.png)",
        "",
        "![error against keypoint noise](sigma.png)",
        "",
    ]
    return "\n".join(parts)


def plot_results(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    conds = list(result["suite"]["conditions"])
    bars = [(m, False) for m in list(MAIN_METHODS) + list(ABLATIONS)] + [("diffcap", True)]
    bars = [(m, ref) for m, ref in bars if any(_get(result, "methods", m, c, refine=ref) for c in conds)]
    methods = [REFINED if ref else m for m, ref in bars]
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(methods), 3.6), dpi=110)
    w = 0.8 / max(1, len(conds))
    for k, c in enumerate(conds):
        vals = [(_get(result, "methods", m, c, refine=ref) or {}).get("mpjpe_mm", np.nan) for m, ref in bars]
        ax.bar(np.arange(len(methods)) + (k - (len(conds) - 1) / 2) * w, vals, w, label=c)
    ax.set_xticks(np.arange(len(methods)), methods, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("MPJPE (mm)")
    ax.legend(fontsize=8)
    ax.set_title("error per method and capture condition", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "methods.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(4.5, 3.2), dpi=110)
    sig = result["suite"]["sigmas"]
    for m, ref in _sigma_curves(result["suite"]):
        ys = [
            (
                (
                    _get(result, "methods", m, "clean", refine=ref)
                    if sg == 0
                    else _get(result, "sigma", m, f"noisy:{sg:g}", refine=ref)
                )
                or {}
            ).get("mpjpe_mm", np.nan)
            for sg in sig
        ]
        ax.plot(sig, ys, "o-", label=REFINED if ref else m)
    ax.set_xlabel("keypoint noise sigma (Z = 1 plane)")
    ax.set_ylabel("MPJPE (mm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "sigma.png")
    plt.close(fig)
