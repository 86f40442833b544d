"""The package's imports flow one way (README "Layout"): geometry ← data ← models ← training / evaluation /
inference ← cli, read from the source with ``ast`` (imports inside functions count too: a lazy import is
still a dependency). No two modules import each other, directly or round a loop."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mpf6d"

#: each part of the package and its layer: a module may import only from its own part or lower layers
LAYERS = {
    "errors": 0,
    "configtools": 1,
    "geometry": 2,
    "data": 3,
    "models": 4, "training.config": 4, "render": 4,  # the dataclass configs of models and training sit here
    "checkpoint": 5,
    "config": 6,  # the experiment config: models' and training's dataclasses, read from YAML or a checkpoint
    "evaluation": 7,
    "training": 8, "inference": 8,  # siblings: neither imports the other
    "demo": 9,
    "cli": 10, "__main__": 11,
}


def _modules() -> dict[str, Path]:
    out = {}
    for f in PACKAGE.rglob("*.py"):
        parts = list(f.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The module a dotted import name lands in (``from mpf6d.a import b``: ``mpf6d.a.b`` if a module, else
    ``mpf6d.a``)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


#: what the package root hands out lazily (its ``__getattr__``): ``from mpf6d import NAME`` imports this module
ROOT_EXPORTS = {"Estimator": "mpf6d.inference.estimator"}


def _imports(modules: dict[str, Path], packages: bool = False) -> dict[str, set[str]]:
    """module -> the package's modules it imports anywhere in its file (module level or in a function).
    ``packages``: also the packages above each one that lie outside the module's own (importing
    ``mpf6d.training.config`` runs ``mpf6d/training/__init__.py`` first)."""
    graph: dict[str, set[str]] = {}
    for mod, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("mpf6d"):
                if node.module == "mpf6d":  # the root: __version__ (a constant there) and its lazy exports
                    found |= {ROOT_EXPORTS.get(a.name) for a in node.names}
                    continue
                found |= {_resolve(f"{node.module}.{a.name}", modules) or _resolve(node.module, modules)
                          for a in node.names}
            elif isinstance(node, ast.Import):
                found |= {_resolve(a.name, modules) for a in node.names if a.name.startswith("mpf6d.")}
        if packages:  # the packages entered from outside (a module's own package is running already)
            found |= {pkg for m in found if m for k in range(1, m.count("."))
                      for pkg in [m.rsplit(".", k)[0]] if not mod.startswith(pkg + ".")}
        graph[mod] = {m for m in found if m and m != mod}
    # the root's __getattr__ imports the Estimator only when it is asked for: not a dependency of the package
    graph["mpf6d"] = set()
    return graph


def test_the_import_graph_is_read():
    """The checks below see the imports they are meant to (a reader that found none would pass them all)."""
    graph = _imports(_modules())
    assert "mpf6d.config" in graph["mpf6d.inference.network"]  # a lazy import in a function
    assert "mpf6d.checkpoint" in graph["mpf6d.training.trainer"]  # module level
    assert "mpf6d.models.config" in graph["mpf6d.config"]
    assert "mpf6d.training" in _imports(_modules(), packages=True)["mpf6d.config"]  # its __init__ runs
    assert sum(map(len, graph.values())) > 200


def _part(mod: str) -> str:
    rest = mod.split(".")[1:]
    if rest[:2] == ["training", "config"]:
        return "training.config"
    return rest[0] if rest else "mpf6d"


def test_every_part_of_the_package_has_a_layer():
    parts = {_part(m) for m in _modules()} - {"mpf6d"}
    assert parts <= set(LAYERS), f"parts without a layer in LAYERS: {sorted(parts - set(LAYERS))}"


def test_imports_go_down_the_layers_only():
    modules = _modules()
    upward = sorted(f"{m} -> {d}" for m, deps in _imports(modules).items() if m != "mpf6d" for d in deps
                    if _part(d) != _part(m) and d != "mpf6d" and LAYERS[_part(d)] >= LAYERS[_part(m)])
    assert not upward, "imports against the layers (README 'Layout'):\n" + "\n".join(upward)


def test_no_two_modules_import_each_other_even_round_a_loop():
    graph = _imports(_modules(), packages=True)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    loops: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            loop = []
            while True:
                w = stack.pop()
                loop.append(w)
                if w == v:
                    break
            if len(loop) > 1:
                loops.append(sorted(loop))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not loops, f"modules that import each other (directly or round a loop): {loops}"


def test_inference_never_reaches_the_training_loop():
    """What inference imports, however indirectly (packages' ``__init__`` included), holds no training code
    beyond its config dataclass."""
    graph = _imports(_modules(), packages=True)
    seen: set[str] = set()
    todo = [m for m in graph if m.startswith("mpf6d.inference")]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(graph[m])
    training = sorted(m for m in seen if m.startswith("mpf6d.training") and m not in ("mpf6d.training",
                                                                                     "mpf6d.training.config"))
    assert not training, f"inference reaches {training}"
