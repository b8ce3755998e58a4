"""The project's import graph: layer back-edges and module cycles, read from the source with ast.

The layers point one way (DESIGN.md): swarmlink -> sitl_harness -> ground -> companion ->
radio_drivers, and companion.core imports nothing of the project but itself. Every import counts,
top-level or lazy (inside a function): a lazy import is still a dependency, so it counts for the
back-edges and for the cycles alike (a circle closed by a lazy import cannot deadlock a module's
initialisation, but the modules on it still cannot be understood, tested or replaced one by one).

    python -m tools.import_graph           # summary; exit 1 on a back-edge or a cycle
    python -m tools.import_graph --json    # the whole graph as JSON
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("swarmlink", "sitl_harness", "ground", "companion", "radio_drivers")
"""Top-level packages from the outermost (may import all below it) to the innermost."""


@dataclass(frozen=True)
class Edge:
    """One import: `src` imports `dst`; `lazy` when it sits inside a function or class body."""

    src: str
    dst: str
    lazy: bool
    line: int


def module_name(path: Path, root: Path = ROOT) -> str:
    """`companion/core/ekf.py` -> `companion.core.ekf`; a package's `__init__` is the package."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(node: ast.ImportFrom, src: str, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = src.split(".") if is_package else src.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def edges_of(path: Path, known: set[str], root: Path = ROOT) -> list[Edge]:
    """Every import of a project module in one file, with whether it is lazy."""
    src = module_name(path, root)
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: list[Edge] = []

    def target(name: str) -> str | None:
        # the longest known module that `name` is or lies in
        while name:
            if name in known:
                return name
            name = name.rpartition(".")[0]
        return None

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(
                child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef | ast.Lambda
            )
            if isinstance(child, ast.Import):
                for alias in child.names:
                    dst = target(alias.name)
                    if dst and dst != src:
                        out.append(Edge(src, dst, lazy, child.lineno))
            elif isinstance(child, ast.ImportFrom):
                mod = _resolve(child, src, path.name == "__init__.py")
                for alias in child.names:
                    dst = target(f"{mod}.{alias.name}") or target(mod)
                    if dst and dst != src:
                        out.append(Edge(src, dst, lazy, child.lineno))
            # `if TYPE_CHECKING:` blocks never run: they are not dependencies at run time
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            visit(child, inner)

    visit(tree, False)
    return list(dict.fromkeys(out))  # one edge per import statement, not per imported name


def project_files(root: Path = ROOT) -> list[Path]:
    """The source files of the shipped packages (not tests, benchmarks or scripts)."""
    return sorted(p for pkg in LAYERS if (root / pkg).is_dir() for p in (root / pkg).rglob("*.py"))


def graph(root: Path = ROOT) -> list[Edge]:
    """All import edges between project modules."""
    files = project_files(root)
    known = {module_name(p, root) for p in files}
    return [e for p in files for e in edges_of(p, known, root)]


def layer(module: str) -> int:
    """Index of the module's top-level package in LAYERS (0 = outermost)."""
    return LAYERS.index(module.split(".")[0])


def back_edges(edges: list[Edge]) -> list[Edge]:
    """Imports against the layer order, and companion.core importing outside itself."""
    bad = []
    for e in edges:
        if layer(e.dst) < layer(e.src):
            bad.append(e)
        elif e.src.startswith("companion.core") and not e.dst.startswith("companion.core"):
            bad.append(e)
    return bad


def cycles(edges: list[Edge]) -> list[list[str]]:
    """Strongly connected components (> 1 module) of the import graph, lazy imports included
    (Tarjan)."""
    succ: dict[str, set[str]] = {}
    for e in edges:
        succ.setdefault(e.src, set()).add(e.dst)
        succ.setdefault(e.dst, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0

    def strongconnect(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(succ[v]):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    for v in sorted(succ):
        if v not in index:
            strongconnect(v)
    return found


def package_matrix(edges: list[Edge]) -> dict[str, dict[str, int]]:
    """How many imports go from each top-level package to each other one."""
    out: dict[str, dict[str, int]] = {}
    for e in edges:
        a, b = e.src.split(".")[0], e.dst.split(".")[0]
        if a != b:
            out.setdefault(a, {}).setdefault(b, 0)
            out[a][b] += 1
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the whole graph as JSON")
    args = parser.parse_args(argv)
    edges = graph()
    bad = back_edges(edges)
    cyc = cycles(edges)
    if args.json:
        print(
            json.dumps(
                {
                    "edges": [e.__dict__ for e in edges],
                    "packages": package_matrix(edges),
                    "back_edges": [e.__dict__ for e in bad],
                    "cycles": cyc,
                },
                indent=1,
            )
        )
    else:
        print(f"{len(edges)} imports between {len({e.src for e in edges})} project modules")
        for a, row in package_matrix(edges).items():
            print(f"  {a:13s} -> " + ", ".join(f"{b} ({n})" for b, n in sorted(row.items())))
        print(f"back-edges: {len(bad)}")
        for e in bad:
            print(f"  {e.src} -> {e.dst} (line {e.line}{', lazy' if e.lazy else ''})")
        print(f"cycles: {len(cyc)}")
        for c in cyc:
            print("  " + " <-> ".join(c))
    return 1 if bad or cyc else 0


if __name__ == "__main__":
    sys.exit(main())
