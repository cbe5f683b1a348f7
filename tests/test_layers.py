"""The package's layers, read from the source: no import cycle, no module importing
another's private names, each layer importing only the layers below it, and no
module longer than a screenful of screens."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ppo_jax", "envs")

#: Which layers a layer may import (by module-name prefix); checked for every import,
#: those inside functions too.
ALLOWED: dict[str, tuple[str, ...]] = {
    "envs": ("envs",),
    "ppo_jax.core": ("envs", "ppo_jax.core", "ppo_jax.algos", "ppo_jax.config"),
    "ppo_jax.algos": ("ppo_jax.algos", "ppo_jax.core"),
    "ppo_jax.config": ("envs", "ppo_jax.algos"),
    "ppo_jax.presets": ("ppo_jax.config",),
    "ppo_jax.host": ("envs", "ppo_jax.host", "ppo_jax.core", "ppo_jax.algos", "ppo_jax.config"),
}

#: Lines a module may have (data tables and tests excepted).
MAX_LINES = 450
#: Modules that are mostly a data table, and why.
TABLES = {"ppo_jax/config.py": "the field table: every flag of ppo_jax.train, documented where it is declared"}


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


def _imports(name: str, path: Path) -> list[tuple[str, list[str], int]]:
    """``(module imported, names taken from it, line)`` for every import of ``path``."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                if sub in MODULES:  # `from pkg import module`
                    found.append((sub, [], node.lineno))
                else:
                    found.append((base, [a.name], node.lineno))
    return [(m, names, line) for m, names, line in found if m.split(".")[0] in PACKAGES]


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _target(module: str) -> str:
    """The module of ours an imported name resolves to (``ppo_jax.core.trainer.X`` ->
    ``ppo_jax.core.trainer``)."""
    while module not in MODULES and "." in module:
        module = module.rpartition(".")[0]
    return module


def test_the_module_graph_is_read_whole():
    # the walker sees the layers (a negative control for the checks below)
    assert {"ppo_jax.host.loop", "ppo_jax.core.trainer", "ppo_jax.algos.base", "envs.native"} <= set(MODULES)
    assert "ppo_jax.core.trainer" in {_target(m) for m, _, _ in GRAPH["ppo_jax.host.loop"]}


def find_cycle(edges: dict[str, list[str]]) -> list[str] | None:
    """A cycle of ``edges`` (``[a, b, ..., a]``), or ``None``."""
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> list[str] | None:
        if node in path:
            return path[path.index(node) :] + [node]
        if node in done:
            return None
        for nxt in edges.get(node, []):
            found = visit(nxt, path + [node])
            if found:
                return found
        done.add(node)
        return None

    return next((c for c in (visit(n, []) for n in edges) if c), None)


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": ["b"], "b": ["c"], "c": ["a"], "d": ["a"]}) in (["a", "b", "c", "a"], ["b", "c", "a", "b"])
    assert find_cycle({"a": ["b", "c"], "b": ["c"], "c": []}) is None


def test_no_import_cycle():
    # the package's __init__ (the public API) imports the layers; every module imports it first
    edges = {n: sorted({_target(m) for m, _, _ in imps} - {n, "ppo_jax"}) for n, imps in GRAPH.items()}
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_no_module_imports_private_names_of_another():
    private = [
        f"{name}:{line} takes {n} from {module}"
        for name, imps in GRAPH.items()
        for module, names, line in imps
        for n in names
        if n.startswith("_") and not n.startswith("__") and _target(module) != name
    ]
    assert not private, "\n".join(private)


def test_each_layer_imports_only_the_layers_below_it():
    wrong = []
    for name, imps in GRAPH.items():
        layer = next((p for p in sorted(ALLOWED, key=len, reverse=True) if name == p or name.startswith(p + ".")), None)
        if layer is None:
            continue  # the commands, the tools and the package's API may import any layer
        for module, _, line in imps:
            target = _target(module)
            if target != "ppo_jax" and not any(target == a or target.startswith(a + ".") for a in ALLOWED[layer]):
                wrong.append(f"{name}:{line} imports {target}")
    assert not wrong, "\n".join(wrong)


def test_no_module_is_longer_than_the_limit():
    sources = [*MODULES.values(), *sorted((ROOT / "scripts").glob("*.py"))]
    long = [
        f"{p.relative_to(ROOT)}: {n} lines"
        for p in sources
        if (n := len(p.read_text().splitlines())) > MAX_LINES and str(p.relative_to(ROOT)) not in TABLES
    ]
    assert not long, "\n".join(long)
