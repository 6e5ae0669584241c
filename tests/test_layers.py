"""The import layering of the README, enforced: no module imports one in a layer above its own,
and there is no import cycle between modules or between the packages of one layer.

Every import counts, including those deferred into a function body: a deferred import is still a
dependency, only a hidden one. The layers, lowest first (README, "Layers"):

0 base       pipeline.core (errors, blocks and events, wire schema, transport, site file, CSV)
1 structure  pipeline.structure (FE beam, influence lines, the site's FE model)
2 science    pipeline.identification, pipeline.sim (static-substitute identification; the simulator)
3 loop       pipeline.loop (forward model, residuals, effect library, diagnosis)
4 streaming  pipeline.stream (alignment, integrators, decay detection, streaming identifier)
5 services   acquire, pipeline.service, replay (acquisition, pipeline process + MCAP, replay)
6 app        pipeline.app (the command line and the runs it composes)
7 face       pipeline (the package's __init__: the names a Python user imports, loaded lazily)
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("acquire", "pipeline", "replay")

#: (layer, unit prefixes); a module belongs to the longest matching prefix.
LAYERS: tuple[tuple[int, tuple[str, ...]], ...] = (
    (0, ("pipeline.core", "pipeline.sites")),
    (1, ("pipeline.structure",)),
    (2, ("pipeline.identification", "pipeline.sim")),
    (3, ("pipeline.loop",)),
    (4, ("pipeline.stream",)),
    (5, ("acquire", "pipeline.service", "replay")),
    (6, ("pipeline.app",)),
    (7, ("pipeline",)),
)


def modules() -> dict[str, Path]:
    found = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (anywhere in its body)."""
    edges: dict[str, set[str]] = defaultdict(set)
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                targets = [module] + [f"{module}.{a.name}" for a in node.names]
            else:
                continue
            for target in targets:
                while target and target not in mods:  # a name inside a module: the module
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges[name].add(target)
    # The face imports its names lazily (by module name, on first use): still dependencies.
    import pipeline

    edges["pipeline"] |= set(pipeline._FACE.values())
    return edges


def unit_of(module: str) -> tuple[int, str]:
    best = max((p for _, ps in LAYERS for p in ps
                if module == p or module.startswith(p + ".")), key=len)
    return next(layer for layer, ps in LAYERS if best in ps), best


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one member (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in list(graph):
        if v not in index:
            visit(v)
    return found


def test_every_module_has_a_layer():
    for name in modules():
        unit_of(name)  # raises ValueError (max of nothing) for a module outside every layer


def test_no_import_runs_upward():
    mods = modules()
    upward = []
    for name, targets in sorted(imports(mods).items()):
        own = unit_of(name)[0]
        upward += [f"{name} (layer {own}) imports {t} (layer {unit_of(t)[0]})"
                   for t in sorted(targets) if unit_of(t)[0] > own]
    assert not upward, "\n".join(upward)


def test_no_cycle_between_modules():
    assert not cycles(imports(modules()))


def test_no_cycle_between_packages():
    units: dict[str, set[str]] = defaultdict(set)
    for name, targets in imports(modules()).items():
        units[unit_of(name)[1]] |= {unit_of(t)[1] for t in targets} - {unit_of(name)[1]}
    assert not cycles(units)


def test_the_checker_sees_an_upward_import_and_a_cycle():
    """The checks above can fail: an upward edge and a two-module cycle are found."""
    assert unit_of("pipeline.core.site.config")[0] < unit_of("pipeline.stream.detect.detector")[0]
    assert cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
