"""The import structure of the project's own modules (docs/architecture.md): layers and circles.

Every `import` and `from ... import` of the project's packages is read with `ast`, those inside functions
included (a lazy import is still a dependency), and each resolves to the deepest project module it names.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mhit_core", "jobs", "server", "sim2sim", "bench")

# Circles still to break: none (issue 26 broke the last). A new circle fails the test; one listed here fails it
# too once it is gone (then delete it here).
KNOWN_CIRCLES: set[frozenset[str]] = set()


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


def _graph() -> dict[str, set[str]]:
    mods = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rsplit(".", 1)[0] if "." in name else ""
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    base = ".".join(parts + ([base] if base else []))
                targets = [f"{base}.{a.name}" for a in node.names] or [base]
            for t in targets:
                r = resolve(t)
                if r and r != mod:
                    graph[mod].add(r)
    return graph


def _circles(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: set[frozenset[str]] = set()
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.add(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.add(frozenset(comp))
    return out


def test_the_import_circles_are_the_known_ones_only():
    found = _circles(_graph())
    new = found - KNOWN_CIRCLES
    gone = KNOWN_CIRCLES - found
    assert not new, f"new import circles: {[sorted(c) for c in new]}"
    assert not gone, f"circles gone (remove them from KNOWN_CIRCLES): {[sorted(c) for c in gone]}"


def test_evaluation_never_imports_the_trainer():
    graph = _graph()
    for mod, deps in graph.items():
        if mod.startswith("mhit_core.evaluation"):
            assert "mhit_core.training.runner" not in deps, mod


def test_the_science_never_imports_the_service_and_the_circle_finder_finds_a_circle():
    graph = _graph()
    for mod, deps in graph.items():
        if mod.startswith("mhit_core"):
            bad = [d for d in deps if d.split(".")[0] in ("server", "jobs")]
            assert not bad, (mod, bad)
    # the finder itself: a hand-made circle a -> b -> c -> a beside a tail d -> a
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == {frozenset({"a", "b", "c"})}
