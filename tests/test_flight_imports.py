"""autonomy.flight's imports form a DAG: each module imports on its own in a fresh interpreter,
and no import inside the package (at module level, in a function, or under TYPE_CHECKING)
closes a cycle, so a module's parts never depend on the module that assembles them."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "autonomy.flight"
PACKAGE_DIR = ROOT / "autonomy" / "flight"
MODULES = sorted(PACKAGE if p.stem == "__init__" else f"{PACKAGE}.{p.stem}" for p in PACKAGE_DIR.glob("*.py"))


def _is_main_guard(node: ast.AST) -> bool:
    """``if __name__ == "__main__":`` -- it runs only when the file is ``__main__``, a module of
    its own (``python -m``), never the package's module it also is."""
    if not isinstance(node, ast.If) or not isinstance(node.test, ast.Compare):
        return False
    t = node.test
    return (isinstance(t.left, ast.Name) and t.left.id == "__name__" and len(t.comparators) == 1
            and isinstance(t.comparators[0], ast.Constant) and t.comparators[0].value == "__main__")


def _imported(module: str, tree: ast.Module) -> set[str]:
    """The modules of the package ``module``'s source imports anywhere except its main guard."""
    out: set[str] = set()
    here = module if module == PACKAGE else module.rpartition(".")[0]  # the package a relative import starts at
    stack = [n for n in tree.body if not _is_main_guard(n)]
    while stack:
        node = stack.pop()
        stack.extend(ast.iter_child_nodes(node))
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = here.split(".")
                parts = parts[:len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]  # `from . import x` names module x
        for n in names:
            while n and n not in MODULES:
                n = n.rpartition(".")[0]  # `import autonomy.flight.agent.x` depends on autonomy.flight.agent
            if n and n != module and n != PACKAGE:
                out.add(n)
    return out


def _graph() -> dict[str, set[str]]:
    g = {}
    for m in MODULES:
        path = PACKAGE_DIR / ("__init__.py" if m == PACKAGE else m.rpartition(".")[2] + ".py")
        g[m] = _imported(m, ast.parse(path.read_text(), str(path)))
    return g


def _cycle(g: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``g`` as a path that ends where it starts, or None (depth-first, colours)."""
    colour = dict.fromkeys(g, 0)  # 0 new, 1 on the current path, 2 done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        colour[m] = 1
        path.append(m)
        for n in sorted(g[m]):
            if colour[n] == 1:
                return path[path.index(n):] + [n]
            if colour[n] == 0 and (c := visit(n)):
                return c
        colour[m] = 2
        path.pop()
        return None

    for m in sorted(g):
        if colour[m] == 0 and (c := visit(m)):
            return c
    return None


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None
    tree = ast.parse("from .config import X\nimport autonomy.flight.safety as s\n"
                     "def f():\n    from . import models\n    from ..policy import route\n"
                     "if __name__ == '__main__':\n    from .cli import main\n")
    assert _imported(f"{PACKAGE}.agent", tree) == {f"{PACKAGE}.config", f"{PACKAGE}.safety", f"{PACKAGE}.models"}


def test_flight_imports_form_a_dag():
    g = _graph()
    assert f"{PACKAGE}.agent" in g and g[f"{PACKAGE}.host"], "the walk found the package's modules and imports"
    cycle = _cycle(g)
    assert cycle is None, "import cycle in autonomy.flight: " + " -> ".join(cycle)


def test_each_flight_module_imports_alone():
    # one fresh interpreter per module (an order-dependent import only fails when imported first);
    # started together, so the test waits about as long as the slowest import
    procs = {m: subprocess.Popen([sys.executable, "-c", f"import {m}"], cwd=ROOT, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True) for m in MODULES}
    failed = {}
    for m, p in procs.items():
        out, _ = p.communicate(timeout=240)
        if p.returncode != 0:
            failed[m] = out[-2000:]
    assert not failed, "modules that fail to import on their own:\n" + "\n".join(f"{m}:\n{o}" for m, o in failed.items())


@pytest.mark.parametrize("module", ["autonomy.flight.agent", "autonomy.flight.cli"])
def test_swarm_agent_runs_as_a_module(module):
    r = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and "swarm-agent" in r.stdout, r.stderr[-2000:]
