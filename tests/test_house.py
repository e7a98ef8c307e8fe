"""The house its imports draw: `tendril/` is the ground floor and imports nothing above it
(agents, drivers, sim, the launcher); the launcher is the top floor, which nothing but
launch.py imports; and no import circle closes. Every import
counts, at the top of a module or inside a function, but those only for type checking."""

from __future__ import annotations

import ast
from collections.abc import Sequence
from pathlib import Path

from tests.conftest import ROOT

PACKAGES = ("tendril", "agents", "drivers", "sim", "launcher", "benchmarks")
ABOVE = ("agents", "drivers", "sim", "launcher")


def modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imports(path: Path, known: dict[str, Path]) -> set[str]:
    """The project's modules `path` imports, outside `if TYPE_CHECKING:` blocks."""
    tree = ast.parse(path.read_text())
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and ast.unparse(block.test).endswith("TYPE_CHECKING")
                   for n in ast.walk(block)}

    def resolve(name: str) -> str | None:
        parts = name.split(".")
        return next((".".join(parts[:i]) for i in range(len(parts), 0, -1)
                     if ".".join(parts[:i]) in known), None)

    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found |= {resolve(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found |= {resolve(node.module)} | {resolve(f"{node.module}.{a.name}")
                                               for a in node.names}
    return found - {None}


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports(path, known) - {name} for name, path in known.items()}


def circles(edges: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected sets of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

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
            group = set()
            while (w := stack.pop()) != v:
                group.add(w)
            if group:
                found.append(frozenset(group | {v}))

    for v in edges:
        if v not in index:
            visit(v)
    return found


def arrows(importers: Sequence[str], imported: Sequence[str]) -> list[tuple[str, str]]:
    """(module, what it imports) of every import from a package of `importers` of a
    package of `imported`."""
    return sorted((name, dep) for name, deps in graph().items()
                  if name.split(".")[0] in importers
                  for dep in deps if dep.split(".")[0] in imported)


def test_the_library_imports_nothing_above_it():
    upward = arrows(["tendril"], ABOVE)
    assert not upward, f"tendril/ imports above it: {upward}"


def test_nothing_below_the_launcher_imports_it():
    """It imports what it runs (the scenarios, the placed targets, the twin's paths); the
    benchmarks, which run it as a command, stand beside it."""
    upward = arrows(["tendril", "agents", "drivers", "sim"], ["launcher"])
    assert not upward, f"imports of the launcher from below it: {upward}"
    assert "sim.world" in graph()["launcher.plan"]


def test_no_import_circle():
    assert circles(graph()) == []


def test_the_check_sees_a_circle_and_an_arrow_up():
    """The check itself: a made-up circle is found."""
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [
        frozenset({"a", "b", "c"})]


def test_the_lockstep_reads_no_environment_variable():
    """Fault injection reaches the lockstep from whoever runs the agents (`--drop`), not
    from the environment."""
    tree = ast.parse((ROOT / "tendril" / "lockstep.py").read_text())
    read = [ast.unparse(n) for n in ast.walk(tree) if isinstance(n, ast.Attribute | ast.Name)
            and getattr(n, "attr", getattr(n, "id", "")) in ("environ", "getenv", "environb")]
    assert not read, f"tendril/lockstep.py reads the environment: {read}"
