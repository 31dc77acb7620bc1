"""The import structure: no cycles, ``sb3_safedqn`` knows no env and no study, and the experiments' four
layers import only downwards (jobs -> analysis -> figures -> studies -> the command line), with no
import hidden inside a function to dodge a cycle.

Imports inside functions count as imports here, as they do for a cycle: hiding one does not break it.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Each first-party package and the folder that holds it.
PACKAGES = {"experiments": ROOT, "sb3_safedqn": ROOT, "freeflight": ROOT / "envs"}
#: The experiments' layers, lowest first; a module under experiments/ but in none of them (the command
#: line and the ``python -m experiments.<study>`` aliases), and any ``__main__``, is above them all.
LAYERS = ("experiments.jobs", "experiments.analysis", "experiments.figures", "experiments.studies")

Files = dict[str, Path]


def modules(package: str, base: Path) -> Files:
    """Every module of ``package`` under ``base`` by dotted name (a package by its own name)."""
    found = {}
    for path in sorted((base / package).rglob("*.py")):
        found[".".join(path.relative_to(base).with_suffix("").parts).removesuffix(".__init__")] = path
    return found


def first_party() -> Files:
    return {name: path for package, base in PACKAGES.items() for name, path in modules(package, base).items()}


def imports(name: str, files: Files) -> Iterator[tuple[str, int, bool]]:
    """(imported module of ``files``, line, whether inside a function) for every import in module ``name``."""
    path = files[name]
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    functions = [node for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))]
    inside = {id(node) for function in functions for node in ast.walk(function)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
        else:
            continue
        for target in dict.fromkeys(targets):
            while target and target not in files:
                target = target.rpartition(".")[0]
            # A submodule importing its own package's __init__ is Python's import order, not a dependency.
            if target and target != name and not name.startswith(target + "."):
                yield target, node.lineno, id(node) in inside


def graph(files: Files) -> dict[str, set[str]]:
    return {name: {target for target, _, _ in imports(name, files)} for name in files}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(edges[node]):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def layer(name: str) -> int:
    """The module's layer: 0 for jobs ... 3 for studies, 4 for the command line above them."""
    if name.endswith(".__main__"):  # an entry point, which nothing imports
        return len(LAYERS)
    for i, prefix in enumerate(LAYERS):
        if name == prefix or name.startswith(prefix + "."):
            return i
    return len(LAYERS)


def upward_imports(files: Files) -> list[str]:
    """Every import of a higher layer from a lower one, under experiments/."""
    return [
        f"{name}:{line} imports {target}"
        for name in files
        if name.startswith("experiments")
        for target, line, _ in imports(name, files)
        if target.startswith("experiments.") and layer(target) > layer(name)
    ]


def hidden_imports(files: Files) -> list[str]:
    """Imports inside functions under experiments/ that are first-party, or that give no reason on their line.
    (An optional, heavy dependency such as Ray is imported where it is needed, and says so.)"""
    found = []
    for name, path in files.items():
        if not name.startswith("experiments"):
            continue
        lines = path.read_text().splitlines()
        tree = ast.parse("\n".join(lines))
        for function in (n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))):
            for node in (n for n in ast.walk(function) if isinstance(n, (ast.Import, ast.ImportFrom))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                local = isinstance(node, ast.ImportFrom) and node.level > 0
                if local or any(n.split(".")[0] in PACKAGES for n in names):
                    found.append(f"{name}:{node.lineno} imports {names} inside {function.name}")
                elif "#" not in lines[node.lineno - 1]:
                    found.append(f"{name}:{node.lineno} imports {names} inside {function.name} without saying why")
    return found


FILES = first_party()


@pytest.mark.parametrize("package", ["experiments", "sb3_safedqn", "freeflight"])
def test_no_package_has_an_import_cycle(package):
    assert cycles(graph(modules(package, PACKAGES[package]))) == []


def test_the_library_imports_no_env_and_no_study():
    wrong = [
        f"{name}:{line} imports {target}"
        for name in modules("sb3_safedqn", ROOT)
        for target, line, _ in imports(name, FILES)
        if target.split(".")[0] in ("freeflight", "experiments")
    ]
    assert wrong == []


def test_the_experiments_layers_import_only_downwards():
    assert upward_imports(FILES) == []
    # The package itself is documentation only: importing one layer does not import the others.
    assert list(imports("experiments", FILES)) == []


def test_no_import_hides_inside_a_function():
    assert hidden_imports(FILES) == []


def test_the_checks_find_a_cycle_an_upward_import_and_a_hidden_one(tmp_path):
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    for folder in ("experiments/jobs", "experiments/studies"):
        (tmp_path / folder).mkdir(parents=True)
        (tmp_path / folder / "__init__.py").write_text("")
    (tmp_path / "experiments" / "__init__.py").write_text("")
    (tmp_path / "experiments" / "jobs" / "specs.py").write_text("def f():\n    from experiments.studies import paper\n")
    (tmp_path / "experiments" / "studies" / "paper.py").write_text("from ..jobs import specs\n")
    files = modules("experiments", tmp_path)
    assert list(imports("experiments.jobs.specs", files)) == [
        ("experiments.studies.paper", 2, True),
        ("experiments.studies", 2, True),
    ]
    assert cycles(graph(files)) == [["experiments.jobs.specs", "experiments.studies.paper"]]
    assert upward_imports(files) == [
        "experiments.jobs.specs:2 imports experiments.studies.paper",
        "experiments.jobs.specs:2 imports experiments.studies",
    ]
    assert hidden_imports(files) == ["experiments.jobs.specs:2 imports ['experiments.studies'] inside f"]
