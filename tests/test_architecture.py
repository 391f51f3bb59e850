"""The package's import structure: data flow down the pipeline's stages, no cycles.

Every ``import`` of a ``granular_sound`` module anywhere in the source (also inside
functions) is collected from the syntax tree. A module may import its own stage and the
stages below it, never one above; and the graph of module imports has no cycle.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "granular_sound"

# lowest first; a stage may import only itself and the stages before it
STAGES = (
    ("errors", "version", "resources"),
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


def _imports(path: Path, source: str | None = None) -> set[str]:
    """Absolute names of the granular_sound modules (or packages) imported by a file."""
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    found = set()
    text = path.read_text() if source is None else source
    for node in ast.walk(ast.parse(text, str(path))):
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


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of a directed graph (as a closed path), or None (depth-first search)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                return stack[stack.index(t):] + [t]
            if t not in state and (found := visit(t)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_cycle():
    # a module's own package __init__ runs before it: not a cycle of the code's making
    graph = {m: {t for t in ts if t in GRAPH} - _package_inits_of(m) for m, ts in GRAPH.items()}
    cycle = _find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checker_sees_an_upward_import_and_a_cycle():
    box = SRC / "geometry" / "box.py"
    source = box.read_text() + (
        "\nfrom ..dynamics import kernels\nimport granular_sound.study.tasks\n")
    found = _imports(box, source)
    assert {"granular_sound.dynamics.kernels", "granular_sound.study.tasks"} <= found
    assert all(_level(m) > _level("granular_sound.geometry.box") for m in found - GRAPH[
        "granular_sound.geometry.box"])
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_config_and_api_import_no_kernels():
    # writing a study's configuration (reproduce --dump-config) and importing the API must
    # not compile or load any kernel: the names of granular_sound load on first use
    code = ("import sys, contextlib, io\n"
            "import granular_sound\n"
            "from granular_sound.cli.main import main\n"
            "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
            "    rc = main(['reproduce', '--preset', 'tiny', '--dump-config'])\n"
            "assert rc == 0 and 'n = 1024' in out.getvalue(), out.getvalue()\n"
            "heavy = sorted(m for m in ('numba', 'scipy', 'xarray', 'dask', 'matplotlib')\n"
            "               if m in sys.modules)\n"
            "assert not heavy, heavy\n"
            "assert callable(granular_sound.make_packing) and 'numba' in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_api_names_resolve():
    import granular_sound

    for name in granular_sound.__all__:
        assert getattr(granular_sound, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        granular_sound.nonexistent  # noqa: B018
