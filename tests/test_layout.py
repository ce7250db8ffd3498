"""The code's layout, read from the source with ``ast``: no import cycles, the package boundaries of
docs/architecture.md, nothing imported from tests/, and modules and functions of a readable size."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "magician.schemas": {"magician.schemas"},
    "magician.client": {"magician.client", "magician.schemas"},
    "magician.service": {"magician.service", "magician.schemas"},
    "magician.simulator": {"magician.simulator", "magician.client", "magician.schemas"},
    # Training drives in-process sessions of the core through simulated episodes; nothing imports it.
    "magician.training": {"magician.training", "magician.service", "magician.simulator", "magician.client",
                          "magician.schemas"},
}
"""Top package -> the project packages its modules may import (docs/architecture.md)."""
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
LONG_FUNCTION_NOTE = "# long:"
"""A function may exceed MAX_FUNCTION_LINES when a comment in it starting with this says why."""


def project_modules() -> dict[str, Path]:
    """Module name -> file, for every module of the packages pyproject.toml installs."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    modules = {}
    for package, folder in setuptools["package-dir"].items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join([package, *parts])] = path
    return modules


MODULES = project_modules()


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the import nodes under ``if TYPE_CHECKING:`` (annotations, never executed)."""
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            skipped |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return skipped


def imported_names(path: Path, module: str | None) -> set[str]:
    """Every module name ``path`` imports, at any depth (functions included), relative imports
    resolved against ``module``; ``from X import y`` counts as X.y when that is a module."""
    tree = ast.parse(path.read_text(), str(path))
    skipped = _type_checking_only(tree)
    package = None
    if module is not None:
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                if package is None:  # a script's relative import fails when it runs; nothing to resolve
                    continue
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                names.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base)
    return names


def import_graph() -> dict[str, set[str]]:
    return {name: {m for m in imported_names(path, name) if m in MODULES and m != name}
            for name, path in MODULES.items()}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return cycles


def test_the_layout_test_sees_imports_cycles_and_type_checking_blocks(tmp_path):
    source = tmp_path / "probe.py"
    source.write_text(
        "from typing import TYPE_CHECKING\n"
        "from .session_view import SessionView\n"
        "def f():\n    from magician.simulator.scenes import load_scene\n"
        "if TYPE_CHECKING:\n    from .session_state import SessionState\n"
    )
    names = imported_names(source, "magician.service.probe")
    assert {"magician.service.session_view", "magician.simulator.scenes"} <= names
    assert "magician.service.session_state" not in names
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_no_two_modules_import_each_other():
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles (counting imports inside functions): " + "; ".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_boundaries_hold(package):
    wrong = []
    for name, path in MODULES.items():
        if name != package and not name.startswith(package + "."):
            continue
        for imported in imported_names(path, name):
            top = ".".join(imported.split(".")[:2])
            if imported.startswith("magician.") and top not in ALLOWED[package]:
                wrong.append(f"{name} imports {imported}")
    assert not wrong, f"{package} may import only {sorted(ALLOWED[package])}: " + "; ".join(wrong)


def test_nothing_outside_tests_imports_from_tests():
    test_modules = {p.stem for p in (ROOT / "tests").glob("*.py")}
    sources = {name: path for name, path in MODULES.items()}
    sources.update({f"bench/{p.name}": p for p in (ROOT / "bench").glob("*.py")})
    wrong = []
    for name, path in sources.items():
        text = path.read_text()
        imported = imported_names(path, name if name in MODULES else None)
        if {m.split(".")[0] for m in imported} & (test_modules | {"tests"}):
            wrong.append(f"{name} imports a test module")
        if "sys.path" in text and "tests" in text:
            wrong.append(f"{name} changes sys.path and mentions tests/")
    assert not wrong, "; ".join(wrong)


def test_modules_and_functions_are_of_a_readable_size():
    too_long = []
    sources = list(MODULES.values()) + sorted((ROOT / "bench").glob("*.py"))
    for path in sources:
        lines = path.read_text().splitlines()
        where = path.relative_to(ROOT)
        if len(lines) > MAX_MODULE_LINES:
            too_long.append(f"{where}: {len(lines)} lines (at most {MAX_MODULE_LINES})")
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                body = lines[node.lineno - 1: node.end_lineno]
                if length > MAX_FUNCTION_LINES and not any(l.strip().startswith(LONG_FUNCTION_NOTE) for l in body):
                    too_long.append(f"{where}:{node.lineno} {node.name}() is {length} lines "
                                    f"(at most {MAX_FUNCTION_LINES} without a '{LONG_FUNCTION_NOTE}' comment saying why)")
    assert not too_long, "\n".join(too_long)


def test_every_package_says_what_it_holds():
    packages = [path for path in MODULES.values() if path.name == "__init__.py"]
    assert len(packages) >= 4
    for path in packages:
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        assert doc and "placeholder" not in doc.lower(), f"{path.relative_to(ROOT)} needs a docstring that says what it holds"


def test_one_docstring_style():
    """Argument lists are Google style (``Args:`` with indented entries), never numpydoc's
    underlined sections, so the package reads one way."""
    underlined = []
    for path in MODULES.values():
        lines = path.read_text().splitlines()
        for k, (line, below) in enumerate(zip(lines, lines[1:])):
            if line.strip() in {"Parameters", "Returns", "Raises", "Yields"} and set(below.strip()) == {"-"}:
                underlined.append(f"{path.relative_to(ROOT)}:{k + 1}")
    assert not underlined, f"numpydoc sections (use 'Args:' / 'Returns:'): {underlined}"
