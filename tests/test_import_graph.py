"""No import circle inside `locus_runtime/`: every arrow between its modules points one way.

The graph is read from the source with `ast`, so it sees what a run might not. It counts every
`import` statement anywhere in a module: top level, inside functions (the lazy imports of heavy
dependencies) and under `if TYPE_CHECKING` alike, because a circle through a lazy import is still a
circle in the design, one call away from a partly initialised module. Importing `a.b.c` also counts
as importing the packages `a.b` and `a`, since Python runs their `__init__` first.
"""
from __future__ import annotations

import ast
from pathlib import Path

import locus_runtime


def module_files(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name → source file, for every module and package under `root` (package `package`)."""
    files = {}
    for path in sorted(root.rglob("*.py")):
        parts = [package, *path.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        files[".".join(parts)] = path
    return files


def imported_names(module: str, path: Path) -> set[str]:
    """Absolute dotted names this module's import statements ask for (`from m import x` gives m and m.x)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def import_graph(files: dict[str, Path]) -> dict[str, set[str]]:
    """Module → the modules among `files` (and their parent packages) it imports."""
    graph = {}
    for module, path in files.items():
        targets = set()
        for name in imported_names(module, path):
            parts = name.split(".")
            for n in range(len(parts), 0, -1):  # the name and every package above it
                prefix = ".".join(parts[:n])
                if prefix in files:
                    targets.add(prefix)
        targets.discard(module)
        graph[module] = targets
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as [a, b, …, a], or None (iterative depth-first search)."""
    state = dict.fromkeys(graph, 0)  # 0 unvisited, 1 on the current path, 2 done
    for start in sorted(graph):
        if state[start]:
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state[nxt] == 1:
                return path[path.index(nxt):] + [nxt]
            elif state[nxt] == 0:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph[nxt])))
    return None


def runtime_graph() -> dict[str, set[str]]:
    return import_graph(module_files(Path(locus_runtime.__file__).parent, "locus_runtime"))


def test_locus_runtime_has_no_import_cycle():
    graph = runtime_graph()
    assert len(graph) > 50 and "locus_runtime.baselines.dwa" in graph  # it did read the package
    cycle = find_cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_the_graph_sees_lazy_and_relative_imports_and_cycles(tmp_path):
    """The reader itself: a function-level import is an edge, and a circle through it is found."""
    source = tmp_path / "pkg"
    source.mkdir()
    (source / "__init__.py").write_text("")
    (source / "a.py").write_text("def f():\n    from pkg import b\n")
    (source / "b.py").write_text("from .c import g\n")
    (source / "c.py").write_text("import pkg.a\ng = 1\n")
    graph = import_graph(module_files(source, "pkg"))
    assert graph == {"pkg": set(), "pkg.a": {"pkg", "pkg.b"}, "pkg.b": {"pkg", "pkg.c"}, "pkg.c": {"pkg", "pkg.a"}}
    cycle = find_cycle(graph)
    assert cycle is not None and cycle[0] == cycle[-1] and {"pkg.a", "pkg.b", "pkg.c"} <= set(cycle)
    graph["pkg.c"].discard("pkg.a")
    assert find_cycle(graph) is None


def test_controllers_sit_above_the_core():
    """The registry imports the controllers; the interface module knows none of them."""
    graph = runtime_graph()
    assert {"locus_runtime.policy", "locus_runtime.baselines.dwa", "locus_runtime.baselines.ppo"} \
        <= graph["locus_runtime.controllers"]
    assert not {m for m in graph["locus_runtime.policy"] if m.startswith("locus_runtime.baselines")}
    assert not [m for m, targets in graph.items() if "locus_runtime.controllers" in targets
                and not m.startswith("locus_runtime.commands")]
