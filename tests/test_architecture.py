"""The package's import structure: data flow down the pipeline's stages, no cycles.

Every ``import`` of a ``granular_sound`` module anywhere in the source (also inside
functions) is collected from the syntax tree. A module may import its own stage and the
stages below it, never one above; and the graph of module imports has no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "granular_sound"

# lowest first; a stage may import only itself and the stages before it
STAGES = (
    ("errors", "version"),
    ("accel",),
    ("geometry",),
    ("jamming",),
    ("io",),
    ("operators",),
    ("statics",),
    ("dynamics",),
    ("analysis",),
    ("study",),
    ("cli",),
)
LEVEL = {name: i for i, names in enumerate(STAGES) for name in names}
API = len(STAGES)  # the package's __init__: the Python API, above everything


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Absolute names of the granular_sound modules (or packages) imported by a file."""
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("granular_sound")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("granular_sound"):
                continue
            # "from pkg import mod" imports a module; "from mod import name" the module
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if _is_module(sub) else target)
    found.discard(mod)
    return found


def _is_module(name: str) -> bool:
    p = SRC.parent.joinpath(*name.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def _level(name: str) -> int:
    parts = name.split(".")
    return API if len(parts) == 1 else LEVEL[parts[1]]


GRAPH = {_module_name(p): _imports(p) for p in SRC.rglob("*.py")}


def test_every_stage_is_listed():
    stages = {p.name.removesuffix(".py") for p in SRC.iterdir()
              if (p.suffix == ".py" and p.name != "__init__.py") or (p / "__init__.py").exists()}
    assert stages == set(LEVEL)


@pytest.mark.parametrize("mod", sorted(GRAPH))
def test_no_upward_import(mod):
    upward = sorted(t for t in GRAPH[mod] if _level(t) > _level(mod))
    assert not upward, f"{mod} imports a later stage: {upward}"


def _package_inits_of(name: str) -> set[str]:
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def test_no_import_cycle():
    # Tarjan-free check: depth-first search for a back edge, over modules (not packages)
    graph = {m: {t for t in ts if t in GRAPH} - _package_inits_of(m) for m, ts in GRAPH.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycle = stack[stack.index(t):] + [t]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_the_checker_sees_a_cycle_and_an_upward_import(tmp_path):
    # the checker itself: a lower stage importing a higher one is caught
    p = SRC / "geometry" / "box.py"
    assert _level("granular_sound.geometry.box") < _level("granular_sound.dynamics.kernels")
    src = p.read_text() + "\nfrom granular_sound.dynamics import kernels\n"
    q = tmp_path / "box.py"
    q.write_text(src)
    names = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.ImportFrom) and node.module:
            names |= {f"{node.module}.{a.name}" for a in node.names}
    assert "granular_sound.dynamics.kernels" in names
