"""The project's layers (README, "Layout"): the paper at the bottom, then the other models, the worlds
and their data, training, and the tools; a module imports only modules of its own layer or below, and
no import circle exists. Read from the source (every import statement, those inside functions too,
and importlib's calls with a literal name), so nothing has to be imported to check it."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# layer -> its modules (a folder stands for every module in it); lower layers first
LAYERS = {
    "paper": ["stairs"],
    "models": ["models"],
    "worlds": ["worlds", "envs"],
    "training": ["training", "train"],
    "tools": ["tools", "sweep"],
}
DYNAMIC = {"worlds.registry": ["worlds.smax", "worlds.smac", "worlds.grid", "worlds.mpe", "worlds.mamujoco"]}
# ^ registry.simulator imports a simulator's module by name (importlib), where its first task is made


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted name -> file of every module of the layers."""
    out = {}
    for mods in LAYERS.values():
        for m in mods:
            if (root / f"{m}.py").is_file():
                out[m] = root / f"{m}.py"
            else:
                out.update({f"{m}.{f.stem}": f for f in sorted((root / m).glob("*.py")) if f.stem != "__init__"})
    return out


def imports_of(source: str, known) -> set[str]:
    """The project modules a module's source imports (any statement, at any depth; `from pkg import mod`
    counts as pkg.mod)."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in known}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            subs = {f"{node.module}.{a.name}" for a in node.names} & set(known)
            out |= subs or ({node.module} & set(known))
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module" \
                and node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value in known:
            out.add(node.args[0].value)
    return out


def layer_of(module: str) -> int:
    return next(i for i, mods in enumerate(LAYERS.values()) if module.split(".")[0] in mods)


def import_graph(root: Path = ROOT, extra: dict[str, str] | None = None) -> dict[str, set[str]]:
    """Module -> the project modules it imports; `extra` maps a module to source appended to its own."""
    mods = project_modules(root)
    graph = {m: imports_of(p.read_text() + "\n" + (extra or {}).get(m, ""), mods) - {m} for m, p in mods.items()}
    for m, deps in DYNAMIC.items():
        graph[m] |= set(deps)
    return graph


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """'a -> b' for every import of a module of a higher layer."""
    return sorted(f"{a} -> {b}" for a, deps in graph.items() for b in deps if layer_of(b) > layer_of(a))


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of the graph (its strongly connected components of more than one module),
    by Tarjan's algorithm."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_module_belongs_to_a_layer():
    """Every Python file at the top level or in a layer's folder is a module of LAYERS (a new file
    must take a place in the layers)."""
    top = {p.stem for p in ROOT.glob("*.py")}
    folders = {p.parent.name for p in ROOT.glob("*/*.py") if p.parent.name not in ("tests", "examples", "results")}
    named = {m for mods in LAYERS.values() for m in mods}
    assert top | folders <= named, f"modules outside the layers: {sorted((top | folders) - named)}"
    assert len(project_modules()) >= 25


def test_imports_point_down_and_never_in_a_circle():
    graph = import_graph()
    assert upward_imports(graph) == []
    assert circles(graph) == []
    assert graph["stairs"] == set()                                  # the paper imports no other module


@pytest.mark.parametrize("module, statement, found", [
    ("stairs", "from models import stairs_public", "stairs -> models.stairs_public"),          # paper knows a variant
    ("worlds.datasets", "import train", "worlds.datasets -> train"),                           # worlds reach training
    # inside a function
    ("training.learners", "def f():\n    from tools import pages", "training.learners -> tools.pages"),
])
def test_the_check_fails_on_a_deliberate_upward_import(module, statement, found):
    assert found in upward_imports(import_graph(extra={module: statement}))


def test_the_check_finds_a_deliberate_circle():
    graph = import_graph(extra={"worlds.core": "from worlds import datasets"})    # datasets imports core
    assert any({"worlds.core", "worlds.datasets"} <= set(c) for c in circles(graph))
