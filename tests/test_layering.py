"""The package's imports point one way: down the layers, and never in a circle between subpackages.

Every ``import`` counts, at module level or inside a function (a lazy import is still a
dependency). A *unit* is a subpackage (``diffcap.io``) or a top-level module (``diffcap.cli``).
"""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

#: Lowest first. A unit may import from its own layer and from the layers below.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("__init__", "errors", "atomic", "indices"),
    ("geometry",),
    ("body",),
    ("sensors", "io"),
    ("data",),
    ("intake",),
    ("diffusion",),
    ("models",),
    ("inference", "train"),
    ("eval", "live"),
    ("demo", "cli", "cliargs", "__main__"),
)

#: Upward imports still to be fixed, as (importer, imported) modules, each with a comment saying
#: why and what removes it. Keep it empty: an entry is a debt, not a permission.
ALLOWED_UPWARD: frozenset[tuple[str, str]] = frozenset()


def module_name(path: Path, src: Path) -> str:
    parts = path.relative_to(src).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_edges(src: Path, package: str = "diffcap") -> set[tuple[str, str]]:
    """Every (importer, imported) pair of modules inside ``package``, from the source alone."""
    files = {module_name(p, src): p for p in sorted((src / package).rglob("*.py"))}
    edges: set[tuple[str, str]] = set()
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the importer's package, up level - 1 more
                    anchor = name.split(".")[: len(name.split(".")) - node.level + is_pkg]
                    base = ".".join([*anchor, *([base] if base else [])])
                # ``from pkg import sub`` depends on the submodule when there is one.
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            edges |= {(name, t) for t in targets if t == package or t.startswith(package + ".")}
    return edges


def unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def layering_problems(edges: set[tuple[str, str]], allowed: frozenset[tuple[str, str]]) -> list[str]:
    """Upward imports, units without a layer and cycles between units, as readable lines."""
    layer = {u: i for i, units in enumerate(LAYERS) for u in units}
    problems = [f"{u} is in no layer: add it to LAYERS" for u in sorted({unit(m) for e in edges for m in e}
                                                                        - layer.keys())]
    graph: dict[str, set[str]] = {}
    for a, b in sorted(edges - allowed):
        ua, ub = unit(a), unit(b)
        if ua == ub or ua not in layer or ub not in layer:
            continue
        graph.setdefault(ua, set()).add(ub)
        if layer[ub] > layer[ua]:
            problems.append(f"upward import: {a} ({ua}, layer {layer[ua]}) -> {b} ({ub}, layer {layer[ub]})")
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as e:
        problems.append("import cycle between subpackages: " + " -> ".join(e.args[1]))
    return problems


def test_imports_point_down_the_layers():
    assert layering_problems(import_edges(SRC), ALLOWED_UPWARD) == []


def test_allow_list_holds_only_imports_that_still_exist():
    assert ALLOWED_UPWARD <= import_edges(SRC), "remove the fixed entries from ALLOWED_UPWARD"


def test_checker_sees_lazy_upward_imports_and_cycles(tmp_path):
    pkg = tmp_path / "diffcap"
    for sub in ("body", "data", "live"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "body" / "a.py").write_text("def f():\n    from diffcap.live.b import g\n")
    (pkg / "live" / "b.py").write_text("from ..body import a\n")
    (pkg / "data" / "c.py").write_text("import diffcap.body.a\n")
    edges = import_edges(tmp_path)
    assert edges == {("diffcap.body.a", "diffcap.live.b"), ("diffcap.live.b", "diffcap.body.a"),
                     ("diffcap.data.c", "diffcap.body.a")}  # fmt: skip
    problems = layering_problems(edges, frozenset())
    assert any(p.startswith("upward import: diffcap.body.a") for p in problems)
    assert any(p.startswith("import cycle between subpackages") for p in problems)
    assert layering_problems({("diffcap.data.c", "diffcap.body.a")}, frozenset()) == []
