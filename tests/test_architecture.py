"""The layout rules of docs/architecture.md, read from the source (imports and definitions; nothing is imported).

* No import cycle between the modules of ``oasis_modules`` and ``lightning_app``, function-level imports included.
* The rooms import downwards only: ``oasis_modules`` never imports ``lightning_app``; the Lightning core
  (``lightning_app`` outside ``commands``) never imports a command nor argparse.
* A private name (``_name``) is used only in the module that defines it: at most :data:`PRIVATE_BUDGET` imports of one
  from another module, each with its reason in a comment on the import line.
* No function of the packages has more than :data:`MAX_BODY_LINES` lines of body (its docstring excluded).
* No tracker words (``issue 12``) in the packages: code, comments, docstrings and messages say what is, not a story.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("oasis_modules", "lightning_app")
PRIVATE_BUDGET = 5
MAX_BODY_LINES = 80


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()
TREES = {name: ast.parse(path.read_text(), str(path)) for name, path in MODULES.items()}


def _absolute(name: str, node: ast.ImportFrom) -> str:
    """The module ``node`` imports from, for a relative import too."""
    if not node.level:
        return node.module or ""
    package = name.split(".") if MODULES[name].name == "__init__.py" else name.split(".")[:-1]
    package = package[: len(package) - node.level + 1]
    return ".".join(package + ([node.module] if node.module else []))


def _imports(name: str):
    """``(line, imported module, imported name or None)`` for every import of ``name``, function-level ones too."""
    for node in ast.walk(TREES[name]):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, None
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(name, node)
            for alias in node.names:
                yield node.lineno, base, alias.name


def _edges() -> dict[str, set[str]]:
    """Which project modules each module imports (``from pkg import sub`` is an import of ``pkg.sub``)."""
    edges: dict[str, set[str]] = {name: set() for name in MODULES}
    for name in MODULES:
        for _, base, item in _imports(name):
            if item is not None and f"{base}.{item}" in MODULES:
                edges[name].add(f"{base}.{item}")
            elif base in MODULES:
                edges[name].add(base)
    return edges


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), or a module importing itself."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in edges[v]:
                found.append(sorted(component))

    for v in edges:
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle():
    assert _cycles(_edges()) == []


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _room(name: str) -> str:
    if name.startswith("oasis_modules"):
        return "library"
    return "commands" if name.startswith("lightning_app.commands") else "core"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_rooms_import_downwards(name):
    room = _room(name)
    for line, base, _ in _imports(name):
        top = base.split(".")[0]
        if room == "library":
            assert top != "lightning_app", f"{name}:{line} imports {base}: the library never imports lightning_app"
        if room == "core":
            assert not base.startswith("lightning_app.commands"), f"{name}:{line} imports the command {base}"
            assert top != "argparse", f"{name}:{line} imports argparse: options belong to lightning_app.commands"


def _private_imports() -> list[tuple[str, int, str, str]]:
    found = []
    for name in MODULES:
        for line, base, item in _imports(name):
            if base.split(".")[0] not in PACKAGES or item is None or f"{base}.{item}" in MODULES:
                continue
            if item.startswith("_") and not item.startswith("__"):
                found.append((name, line, base, item))
    return found


def test_private_names_stay_in_their_module():
    found = _private_imports()
    assert len(found) <= PRIVATE_BUDGET, "\n".join(f"{n}:{line} imports {b}.{i}" for n, line, b, i in found)
    for name, line, base, item in found:
        text = MODULES[name].read_text().splitlines()
        statement = "\n".join(text[line - 1 : line + 3])
        assert "#" in statement, f"{name}:{line} imports {base}.{item} without a comment saying why"


def _body_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    body = node.body
    first = body[0]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
        body = body[1:]
    return body[-1].end_lineno - body[0].lineno + 1 if body else 0


def test_functions_are_short():
    long = [
        f"{name}.{node.name}: {_body_lines(node)} lines"
        for name, tree in TREES.items()
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and _body_lines(node) > MAX_BODY_LINES
    ]
    assert long == []


TRACKER = re.compile(r"\bissues? #?\d+", re.IGNORECASE)


def test_no_tracker_words_in_the_packages():
    found = [
        f"{path.relative_to(ROOT)}:{i}: {line.strip()}"
        for path in MODULES.values()
        for i, line in enumerate(path.read_text().splitlines(), 1)
        if TRACKER.search(line)
    ]
    assert found == []


def test_architecture_page_names_every_room():
    page = (ROOT / "docs" / "architecture.md").read_text()
    folders = {p.parent.relative_to(ROOT).as_posix() for p in MODULES.values()}
    missing = [f for f in sorted(folders) if f"{f}/" not in page]
    assert missing == []
