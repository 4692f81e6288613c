"""The packages' layout: no import circle among the project's modules.

A circle (orchestration/locate_cli.py and locate_api.py had one) means two modules that cannot be
read, tested or imported one without the other. Every import counts, a function's deferred
ones too: deferring an import hides a circle from Python, not from the reader.
"""

from __future__ import annotations

import ast
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocols", "generator", "trainer", "orchestration")


def _modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    out = {}
    for pkg in packages:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = f.relative_to(root).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def import_graph(root: Path, packages: tuple[str, ...]) -> dict[str, set[str]]:
    """Each module -> the project's modules it imports (``from a import b``: ``a.b`` where
    that is a module, else ``a``)."""
    mods = _modules(root, packages)

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        wanted: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                wanted.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = here[: len(here) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                wanted.add(base)
                wanted.update(f"{base}.{a.name}" for a in node.names)
        graph[name] = {m for w in wanted if (m := resolve(w)) is not None and m != name}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, edges = work[-1]
            w = next(edges, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_no_module_imports_itself_through_others() -> None:
    graph = import_graph(ROOT, PACKAGES)
    assert "orchestration.answers" in graph["orchestration.locate_cli"]  # the graph sees imports
    assert circles(graph) == []


def test_a_circle_is_found(tmp_path: Path) -> None:
    pkg = tmp_path / "p"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from p import b\n")
    (pkg / "b.py").write_text("def f():\n    from .c import g\n")  # deferred: still counts
    (pkg / "c.py").write_text("import p.a\n")
    (pkg / "d.py").write_text("from p.a import x\n")  # imports into the circle, not part of it
    assert circles(import_graph(tmp_path, ("p",))) == [["p.a", "p.b", "p.c"]]


# generator/'s rooms, each a stage that may use those below it and nothing above: the
# ground (errors), then scenes (from files to a prepared, cached scene), then render
# (crops of a prepared scene), fetch (downloads into a tiles folder) and match (a frame found
# in the map, no network) side by side, then
# serve (the stream, the batches, the preview and the viewer), then the commands and their
# settings on top
GROUND, TOP = 0, 4
ROOMS = {"scenes": 1, "render": 2, "fetch": 2, "match": 2, "serve": 3}


def room(module: str) -> tuple[str, int]:
    """A generator module's room and floor."""
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in ROOMS:
        return parts[1], ROOMS[parts[1]]
    if module == "generator.errors":
        return "ground", GROUND
    return "top", TOP


def arrows_up(
    graph: dict[str, set[str]],
    package: str = "generator",
    room_of: Callable[[str], tuple[str, int]] = room,
) -> list[str]:
    """Every import of a ``package`` module by one on its floor in another room, or below."""
    bad = []
    for a, wanted in sorted(graph.items()):
        if not a.startswith(f"{package}."):
            continue
        for b in sorted(wanted):
            if b.startswith(f"{package}.") and b != package:
                (ra, fa), (rb, fb) = room_of(a), room_of(b)
                if ra != rb and fb >= fa:
                    bad.append(f"{a} ({ra}) imports {b} ({rb})")
    return bad


def test_the_generators_rooms_import_only_downward() -> None:
    graph = import_graph(ROOT, ("generator", "protocols"))
    assert {room(m)[0] for m in graph if m.startswith("generator.")} == {*ROOMS, "ground", "top"}
    assert "generator.scenes.cache" in graph["generator.render.rungs"]  # the graph sees rooms
    assert arrows_up(graph) == []


def test_an_arrow_up_between_rooms_is_found() -> None:
    graph = {
        "generator.scenes.cache": {"generator.render.ladder"},  # up a floor
        "generator.render.ladder": {"generator.fetch.safe"},  # across, on one floor
        "generator.serve.stream": {"generator.render.renderer", "generator.errors"},  # down: fine
        "generator.fetch.safe": set(),
    }
    assert arrows_up(graph) == [
        "generator.render.ladder (render) imports generator.fetch.safe (fetch)",
        "generator.scenes.cache (scenes) imports generator.render.ladder (render)",
    ]


# trainer/'s rooms, by concept: the ground (the run's config, errors, settings), then the
# networks and the data side by side, then inference (which uses the networks), then the
# training loop and its log on top
TRAINER_GROUND = {"trainer.config", "trainer.errors", "trainer.settings"}
TRAINER_ROOMS = {"nets": 1, "data": 1, "infer": 2}


def trainer_room(module: str) -> tuple[str, int]:
    """A trainer module's room and floor."""
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in TRAINER_ROOMS:
        return parts[1], TRAINER_ROOMS[parts[1]]
    if module in TRAINER_GROUND:
        return "ground", GROUND
    return "top", TOP


def trainer_arrows_up(graph: dict[str, set[str]]) -> list[str]:
    return arrows_up(graph, "trainer", trainer_room)


def test_the_trainers_rooms_import_only_downward() -> None:
    graph = import_graph(ROOT, ("trainer", "protocols"))
    rooms = {trainer_room(m)[0] for m in graph if m.startswith("trainer.")}
    assert rooms == {*TRAINER_ROOMS, "ground", "top"}
    assert "trainer.nets.models" in graph["trainer.infer.hints"]  # the graph sees rooms
    assert trainer_arrows_up(graph) == []


def test_an_arrow_up_between_the_trainers_rooms_is_found() -> None:
    graph = {
        "trainer.nets.models": {"trainer.infer.hints"},  # up a floor
        "trainer.data.stream": {"trainer.nets.loss"},  # across, on one floor
        "trainer.infer.locate": {"trainer.train"},  # up to the loop
        "trainer.train": {"trainer.infer.hints", "trainer.config"},  # down: fine
    }
    assert trainer_arrows_up(graph) == [
        "trainer.data.stream (data) imports trainer.nets.loss (nets)",
        "trainer.infer.locate (infer) imports trainer.train (top)",
        "trainer.nets.models (nets) imports trainer.infer.hints (infer)",
    ]
