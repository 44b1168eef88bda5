"""The packages' import rules, checked on the source: no import circle anywhere, one-way layers.

Every import statement counts, also those inside functions (a lazy import hides a circle from
the interpreter, not from a reader), except those under ``if TYPE_CHECKING:``, which never run
(annotations only). A module's parent packages are not counted as imported by it (importing
``a.b.c`` runs ``a/__init__`` and ``a/b/__init__``, which only re-export, lazily).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("plant_models", "fmu_controller", "cosim")
#: What each top-level package may import of the others (one-way layers).
ALLOWED = {"plant_models": set(), "fmu_controller": {"plant_models"}, "cosim": {"plant_models", "fmu_controller"}}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
            if "__pycache__" not in p.parts and not p.name.endswith("_fmu.py")}


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """Project modules ``path`` imports (the deepest known module of each dotted name)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    found: set[str] = set()

    def resolve(dotted: str) -> str | None:
        while dotted and dotted not in known:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    skipped = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and _is_type_checking(block.test)
               for stmt in block.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_package else name.split(".")[:-1]
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        for t in targets:
            mod = resolve(t)
            if mod is not None and mod != name and not name.startswith(mod + "."):
                found.add(mod)
    return found


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {name: _imports(path, name, known) for name, path in mods.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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


def test_no_import_circle_anywhere():
    assert _cycles(_graph()) == []


def test_the_layers_import_one_way():
    bad = [f"{mod} imports {dep}" for mod, deps in _graph().items() for dep in deps
           if dep.split(".")[0] != mod.split(".")[0] and dep.split(".")[0] not in ALLOWED[mod.split(".")[0]]]
    assert bad == []


def test_the_hil_package_imports_nothing_else_of_cosim():
    bad = [f"{mod} imports {dep}" for mod, deps in _graph().items() if mod == "cosim.hil" or mod.startswith("cosim.hil.")
           for dep in deps if dep.startswith("cosim.") and dep != "cosim.hil" and not dep.startswith("cosim.hil.")]
    assert bad == []


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_imports_for_annotations_only_are_not_edges(tmp_path):
    path = tmp_path / "x.py"
    path.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from cosim.core.master import X\n"
                    "import cosim.core.system\n")
    known = {"cosim.core.master", "cosim.core.system", "cosim.x"}
    assert _imports(path, "cosim.x", known) == {"cosim.core.system"}


@pytest.mark.parametrize("source", ["from cosim.core.master import run_system\n",
                                    "from .master import run_system\n", "from . import master\n"])
def test_imports_resolve_absolute_and_relative_names(tmp_path, source):
    path = tmp_path / "x.py"
    path.write_text(source)
    known = {"cosim", "cosim.core", "cosim.core.master", "cosim.core.x"}
    assert _imports(path, "cosim.core.x", known) == {"cosim.core.master"}


#: What each part of ``cosim`` may import of the others: core <- packaging <- paper <- tools,
#: the HIL package alone, the command line on top (its parser in ``cli``, its handlers in ``cli_commands``,
#: those of the HIL subcommands in ``cli_hil_commands``, ``platform-check``'s in ``cli_platform_commands``).
COSIM_LAYERS = {
    "cosim.core": set(),
    "cosim.packaging": {"cosim.core"},
    "cosim.paper": {"cosim.core", "cosim.packaging"},
    "cosim.tools": {"cosim.core", "cosim.packaging", "cosim.paper"},
    "cosim.hil": set(),
    "cosim.cli": {"cosim.core", "cosim.packaging", "cosim.paper", "cosim.tools", "cosim.hil", "cosim.cli_commands",
                  "cosim.cli_platform_commands"},
    "cosim.cli_commands": {"cosim.core", "cosim.packaging", "cosim.paper", "cosim.tools", "cosim.hil",
                           "cosim.cli_hil_commands", "cosim.cli_platform_commands"},
    "cosim.cli_platform_commands": {"cosim.core", "cosim.packaging", "cosim.tools"},
    "cosim.cli_hil_commands": {"cosim.core", "cosim.tools", "cosim.hil"},
    "cosim.__main__": {"cosim.cli"},
}


def _part(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "cosim" and len(parts) > 1 else parts[0]


def test_the_parts_of_cosim_import_one_way():
    graph = _graph()
    parts = {_part(m) for m in graph if m.startswith("cosim.")}
    assert parts == set(COSIM_LAYERS), "a new part of cosim needs its line in COSIM_LAYERS"
    bad = [f"{mod} imports {dep}" for mod, deps in graph.items() if mod.startswith("cosim.") for dep in deps
           if dep.startswith("cosim.") and _part(dep) != _part(mod) and _part(dep) not in COSIM_LAYERS[_part(mod)]]
    assert bad == []


def test_the_core_needs_no_controller():
    assert [f"{m} imports {d}" for m, deps in _graph().items() if m.startswith("cosim.core")
            for d in deps if d.startswith("fmu_controller")] == []


#: The size a module and a function may have (the house rule: small modules named for what they do).
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 400, 60


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_no_module_is_longer_than_the_house_rule():
    long = {str(p.relative_to(ROOT)): n for p in _sources()
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert long == {}, f"modules above {MAX_MODULE_LINES} lines: split them by role"


def test_no_function_is_longer_than_the_house_rule_without_a_reason():
    """A longer function says why in its docstring ("Long because ...")."""
    long = []
    for p in _sources():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES and "Long because" not in (ast.get_docstring(node) or ""):
                    long.append(f"{p.relative_to(ROOT)}:{node.lineno} {node.name} ({lines} lines)")
    assert long == []
