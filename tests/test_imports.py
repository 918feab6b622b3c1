"""No import cycle in ``dcpi/`` or ``benchmarks/`` (issue 37): every module's imports, read with
``ast`` (nothing is executed; imports inside functions count, as they are dependencies too),
form a graph without a cycle."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def module_names(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """``{dotted name: file}`` of every ``.py`` file under ``root/<package>``
    (``pkg/__init__.py`` is ``pkg``)."""
    names = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            names[".".join(parts)] = path
    return names


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that the module ``name`` (file ``path``) imports."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    # a folder of scripts (no __init__.py): run as `python folder/x.py`, its siblings import by bare name
    scripts = not (path.parent / "__init__.py").exists()
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)] if package else []
                stem = ".".join([*base, node.module] if node.module else base)
            else:
                stem = node.module or ""
            # `from pkg import mod` imports the module pkg.mod; `from mod import name` imports mod
            targets = [f"{stem}.{alias.name}" if f"{stem}.{alias.name}" in known else stem for alias in node.names]
        else:
            continue
        for target in targets:
            if scripts and target not in known and f"{package}.{target.split('.')[0]}" in known:
                target = f"{package}.{target}"
            # `import a.b.c` of a module outside the set may still name a package inside it
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (``[a, b, ..., a]``), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def import_graph(root: Path, packages: tuple[str, ...]) -> dict[str, set[str]]:
    names = module_names(root, packages)
    known = set(names)
    return {name: imports_of(name, path, known) for name, path in names.items()}


# ------------------------------------------------------------------------- the walker itself
def write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def test_a_cycle_through_a_lazy_relative_import_is_found(tmp_path):
    write(tmp_path, {
        "fake/__init__.py": "",
        "fake/a.py": "from fake import b\n",
        "fake/b.py": "import os\nfrom fake.sub.c import thing\n",
        "fake/sub/__init__.py": "",
        "fake/sub/c.py": "def thing():\n    from .. import a\n    return a\n",
    })
    graph = import_graph(tmp_path, ("fake",))
    assert graph["fake.a"] == {"fake.b"} and graph["fake.b"] == {"fake.sub.c"} and graph["fake.sub.c"] == {"fake.a"}
    assert find_cycle(graph) == ["fake.a", "fake.b", "fake.sub.c", "fake.a"]


def test_a_package_without_a_cycle_passes(tmp_path):
    write(tmp_path, {
        "fake/__init__.py": "from fake.a import f\n",
        "fake/a.py": "from .b import g\nimport fake.b as bb\n\ndef f():\n    return g()\n",
        "fake/b.py": "import json\n\ndef g():\n    return json.dumps(1)\n",
    })
    graph = import_graph(tmp_path, ("fake",))
    assert graph == {"fake": {"fake.a"}, "fake.a": {"fake.b"}, "fake.b": set()}
    assert find_cycle(graph) is None


def test_scripts_that_import_each_other_by_bare_name_are_a_cycle(tmp_path):
    write(tmp_path, {
        "tools/a.py": "import b\n",
        "tools/b.py": "from a import x\nimport json\n",
        "tools/c.py": "import a\n",
    })
    graph = import_graph(tmp_path, ("tools",))
    assert graph == {"tools.a": {"tools.b"}, "tools.b": {"tools.a"}, "tools.c": {"tools.a"}}
    assert find_cycle(graph) == ["tools.a", "tools.b", "tools.a"]


# ------------------------------------------------------------------------------ the project
@pytest.mark.parametrize("packages", [("dcpi",), ("dcpi", "benchmarks")])
def test_the_project_has_no_import_cycle(packages):
    graph = import_graph(ROOT, packages)
    assert "dcpi.cli" in graph and "dcpi.commands" in graph
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)
