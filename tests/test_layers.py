"""The package's layers, read from the source: no import cycle, no module importing
another's private names, each layer importing only the layers below it, no layer taking
names through the package's public API (``ppo_jax/__init__.py``, which imports every
layer), and no module longer than a screenful of screens. Each rule is a function of an
import graph (or of sources) and is also run on a synthetic one that breaks it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ppo_jax", "envs")
API = "ppo_jax"

#: The layers, lowest first, each by its module-name prefixes (a module is in the layer of
#: its longest matching prefix): a module may import its own layer and those before it,
#: never one after it. Read from the imports (those inside functions too):
#:
#: - ``core`` and ``algos`` do import each other as packages: the update rules (``algos/``)
#:   use ``core/``'s networks, observation statistics and losses, and ``core/trainer.py``
#:   runs the update rules. Module by module the direction is strict: core's parts
#:   (networks, normalize, losses, gae, rollout, evaluator) < algos < ``core.trainer``.
#: - ``config`` imports ``algos`` (each algorithm's defaults and settings, in a function),
#:   so config sits above algos; ``core.trainer`` imports config.
#: - ``presets`` imports only config; ``tools/plot.py`` and the commands import presets.
#: - ``tools`` loads runs through ``host`` and evaluates through ``core.evaluator``.
#: - the commands and the public API (``ppo_jax/__init__.py``, ``ppo_jax/NAME.py``) are on top.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("envs", ("envs",)),
    ("core's parts", ("ppo_jax.core",)),
    ("algos", ("ppo_jax.algos",)),
    ("config", ("ppo_jax.config",)),
    ("presets", ("ppo_jax.presets",)),
    ("trainer", ("ppo_jax.core.trainer", "ppo_jax.core.program")),
    ("host", ("ppo_jax.host",)),
    ("tools", ("ppo_jax.tools",)),
    ("commands", (API,)),
)
COMMANDS = len(LAYERS) - 1

#: Names of the API module itself that a layer may read from it: the version is a constant
#: of ``ppo_jax/__init__.py``'s own, imported by nothing, and the package is imported (its
#: ``__init__`` run) before any module inside it anyway.
API_CONSTANTS = frozenset({"__version__"})

#: Lines a module may have, and a function (tests excepted).
MAX_LINES = 450
MAX_FUNCTION_LINES = 60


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


def _ours(module: str) -> bool:
    return module.split(".")[0] in PACKAGES


def _target(module: str) -> str:
    """The module of ours an imported name resolves to (``ppo_jax.core.trainer.X`` ->
    ``ppo_jax.core.trainer``)."""
    while module not in MODULES and "." in module:
        module = module.rpartition(".")[0]
    return module


def _absolute(node: ast.ImportFrom, package: str) -> str:
    base = node.module or ""
    if node.level:
        anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(anchor + ([base] if base else []))
    return base


def imports(name: str, source: str, is_package: bool = False) -> list[tuple[str, str | None, int]]:
    """``(module, name taken from it or None, line)`` for every import of ours in module
    ``name``'s ``source``, those inside functions too. A name bound to a module of ours
    (``import ppo_jax``, ``from ppo_jax.algos import base``) is followed to its attribute
    uses: ``ppo_jax.train(...)`` takes ``train`` from ``ppo_jax``, ``base._x`` takes ``_x``
    from ``ppo_jax.algos.base``. ``import P`` of a package counts only what is used of it."""
    tree = ast.parse(source)
    package = name if is_package else name.rpartition(".")[0]
    found: list[tuple[str, str | None, int]] = []
    # local name -> the module of ours it is, for the whole module (scopes are not told apart:
    # a variable of the same name elsewhere is read as the module too, which errs strict)
    bound: dict[str, str] = {}
    counted: dict[str, int] = {}  # local names of `import P` (their lines): recorded by their uses only
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if not _ours(a.name):
                    continue
                if "." in a.name:  # an explicit module: `import ppo_jax.host.run`
                    found.append((a.name, None, node.lineno))
                else:
                    counted[a.asname or a.name] = node.lineno  # `import P [as Q]`: what is used of it
                bound[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node, package)
            for a in node.names:
                sub = f"{base}.{a.name}"
                if sub in MODULES:  # `from pkg import module`
                    found.append((sub, None, node.lineno))
                    bound[a.asname or a.name] = sub
                elif _ours(base):
                    found.append((base, a.name, node.lineno))
    parents = {child: parent for parent in ast.walk(tree) for child in ast.iter_child_nodes(parent)}
    used: set[str] = set()
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Name) and node.id in bound):
            continue
        used.add(node.id)
        module, chain = bound[node.id], node
        while isinstance(parents.get(chain), ast.Attribute) and parents[chain].value is chain:
            chain = parents[chain]
            if f"{module}.{chain.attr}" in MODULES:
                module = f"{module}.{chain.attr}"
            else:
                found.append((module, chain.attr, node.lineno))
                break
        else:
            found.append((module, None, node.lineno))  # the module itself, passed as a value
    for local in counted.keys() - used:  # `import ppo_jax` never used: the package as a whole
        found.append((bound[local], None, counted[local]))
    return [(m, n, line) for m, n, line in found if _ours(m)]


def reexports(name: str, source: str, is_package: bool = False) -> dict[str, tuple[str, str | None]]:
    """What a module binds at its top level from another module of ours:
    ``{bound name: (module, its name there or None for a module)}`` — its
    ``from M import X [as Y]`` lines, and for the API the command modules its lazy
    ``__getattr__`` returns (``ppo_jax.evaluate``, the module of that name)."""
    tree = ast.parse(source)
    package = name if is_package else name.rpartition(".")[0]
    out: dict[str, tuple[str, str | None]] = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            base = _absolute(node, package)
            for a in node.names:
                sub = f"{base}.{a.name}"
                if sub in MODULES:
                    out[a.asname or a.name] = (sub, None)
                elif _ours(base):
                    out[a.asname or a.name] = (base, a.name)
        elif isinstance(node, ast.FunctionDef) and node.name == "__getattr__":
            for const in ast.walk(node):
                if isinstance(const, ast.Constant) and f"{name}.{const.value}" in MODULES:
                    out[str(const.value)] = (f"{name}.{const.value}", None)
    return out


REEXPORTS = {n: reexports(n, p.read_text(), p.name == "__init__.py") for n, p in MODULES.items()}


def resolve(module: str, name: str | None) -> str:
    """The module of ours that defines ``name`` taken from ``module``: a name a module only
    re-exports (``from ppo_jax import TrainConfig``) is followed to where it is defined
    (``ppo_jax.config``)."""
    module = _target(module)
    seen = set()
    while name is not None and name in REEXPORTS.get(module, {}) and (module, name) not in seen:
        seen.add((module, name))
        module, name = REEXPORTS[module][name]
        module = _target(module)
    return module


GRAPH = {name: imports(name, path.read_text(), path.name == "__init__.py") for name, path in MODULES.items()}


def layer_of(module: str) -> int:
    """The index in :data:`LAYERS` of ``module``'s layer (its longest matching prefix)."""
    matches = [
        (len(prefix), i)
        for i, (_, prefixes) in enumerate(LAYERS)
        for prefix in prefixes
        if module == prefix or module.startswith(prefix + ".")
    ]
    assert matches, f"{module} is in no layer of LAYERS"
    return max(matches)[1]


def edges(graph: dict[str, list[tuple[str, str | None, int]]]) -> dict[str, list[str]]:
    """``{module: the modules it imports}``, every name resolved to its defining module."""
    return {n: sorted({resolve(m, x) for m, x, _ in imps} - {n}) for n, imps in graph.items()}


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


def private_imports(graph: dict[str, list[tuple[str, str | None, int]]]) -> list[str]:
    """Each private (``_x``, not dunder) name a module takes from another module."""
    return [
        f"{name}:{line} takes {x} from {resolve(module, x)}"
        for name, imps in graph.items()
        for module, x, line in imps
        if x and x.startswith("_") and not x.startswith("__") and resolve(module, x) != name
    ]


def upward_imports(graph: dict[str, list[tuple[str, str | None, int]]]) -> list[str]:
    """Each import of a module of a later layer than the importer's."""
    return [
        f"{name}:{line} ({LAYERS[layer_of(name)][0]}) imports {target} ({LAYERS[layer_of(target)][0]})"
        for name, imps in graph.items()
        for module, x, line in imps
        if layer_of(target := resolve(module, x)) > layer_of(name) and not (target == API and x in API_CONSTANTS)
    ]


def through_the_api(graph: dict[str, list[tuple[str, str | None, int]]]) -> list[str]:
    """Each name a module below the commands takes from the public API module (other than its
    submodules and :data:`API_CONSTANTS`): the API imports every layer, so such an import
    reaches whatever it re-exports and works only once ``ppo_jax/__init__.py`` got that far."""
    return [
        f"{name}:{line} takes {x or 'the package'} from {API} (import it from {resolve(module, x)})"
        for name, imps in graph.items()
        if layer_of(name) < COMMANDS
        for module, x, line in imps
        if module == API and x not in API_CONSTANTS
    ]


def long_modules(sources: dict[str, str]) -> list[str]:
    """Each of ``{path: source}`` over :data:`MAX_LINES` lines."""
    return [f"{p}: {n} lines" for p, text in sources.items() if (n := len(text.splitlines())) > MAX_LINES]


def long_functions(sources: dict[str, str]) -> list[str]:
    """Each function of ``{path: source}`` over :data:`MAX_FUNCTION_LINES` lines (its ``def``
    to its last line, docstring included)."""
    out = []
    for p, text in sources.items():
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if (n := node.end_lineno - node.lineno + 1) > MAX_FUNCTION_LINES:
                    out.append(f"{p}:{node.lineno} {node.name}: {n} lines")
    return out


def _with(graph: dict[str, list], name: str, source: str) -> dict[str, list]:
    """``graph`` with ``source``'s imports added to module ``name``'s (a synthetic change)."""
    return {**graph, name: [*graph.get(name, []), *imports(name, source, name in ("envs", API))]}


def test_the_module_graph_is_read_whole():
    # the walker sees the layers and follows names to where they are defined
    assert {"ppo_jax.host.loop", "ppo_jax.core.trainer", "ppo_jax.algos.base", "envs.native"} <= set(MODULES)
    assert "ppo_jax.core.trainer" in edges(GRAPH)["ppo_jax.host.loop"]
    assert resolve(API, "TrainConfig") == "ppo_jax.config" and resolve(API, "train") == "ppo_jax.host.run"
    assert resolve(API, "evaluate") == "ppo_jax.evaluate"  # the lazy __getattr__ of a command
    assert resolve(API, "__version__") == API and resolve("envs", "wrap_for_training") == "envs.wrappers"
    # `import ppo_jax` counts what is used of it: tools/export.py reads the version only
    assert ("ppo_jax", "__version__") in {(m, x) for m, x, _ in GRAPH["ppo_jax.tools.export"]}
    assert (API, None) not in {(m, x) for m, x, _ in GRAPH["ppo_jax.tools.export"]}


def test_every_module_is_in_one_layer_and_the_commands_are_the_top_level_only():
    for name in MODULES:
        layer = layer_of(name)
        if layer == COMMANDS:
            assert name == API or name.count(".") == 1, f"{name} is a module of a subpackage: give it a layer"
    assert layer_of("ppo_jax.core.gae") < layer_of("ppo_jax.algos.ppo") < layer_of("ppo_jax.core.trainer")


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": ["b"], "b": ["c"], "c": ["a"], "d": ["a"]}) in (["a", "b", "c", "a"], ["b", "c", "a", "b"])
    assert find_cycle({"a": ["b", "c"], "b": ["c"], "c": []}) is None


def test_no_import_cycle():
    cycle = find_cycle(edges(GRAPH))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_a_cycle_through_the_api_or_between_core_and_algos_is_found():
    # envs taking TrainConfig through the API closes envs -> config -> envs
    cycle = find_cycle(edges(_with(GRAPH, "envs", "from ppo_jax import TrainConfig\n")))
    assert cycle is not None and "ppo_jax.config" in cycle and "envs" in cycle
    # the same, through `import ppo_jax` and an attribute in a function
    cycle = find_cycle(edges(_with(GRAPH, "envs", "import ppo_jax\ndef f():\n    return ppo_jax.TrainConfig\n")))
    assert cycle is not None and "ppo_jax.config" in cycle
    # an update rule running the trainer closes algos -> core.trainer -> algos
    cycle = find_cycle(edges(_with(GRAPH, "ppo_jax.algos.base", "from ppo_jax.core import trainer\n")))
    assert cycle is not None and {"ppo_jax.algos.base", "ppo_jax.core.trainer"} <= set(cycle)


def test_no_module_imports_private_names_of_another():
    private = private_imports(GRAPH)
    assert not private, "\n".join(private)


def test_a_private_name_taken_from_another_module_is_found():
    for source in (
        "from ppo_jax.core.trainer import _chunk\n",
        "from ppo_jax.core import trainer\nx = trainer._chunk\n",  # through the module's attribute
        "from ppo_jax import _host_devices\n",  # the API's own private helper
        "import ppo_jax\nppo_jax._configure_cpu_backend()\n",
    ):
        assert private_imports({"ppo_jax.host.fake": imports("ppo_jax.host.fake", source)}), source
    public = "from ppo_jax.core.trainer import make_train\nimport ppo_jax\nv = ppo_jax.__version__\n"
    assert not private_imports({"ppo_jax.host.fake": imports("ppo_jax.host.fake", public)})


def test_each_layer_imports_only_the_layers_below_it():
    wrong = upward_imports(GRAPH)
    assert not wrong, "\n".join(wrong)


def test_an_upward_import_is_found():
    upward = {
        "ppo_jax.core.networks": "from ppo_jax.algos.base import Samples\n",  # core's parts below algos
        "ppo_jax.algos.ppo": "from ppo_jax.core.trainer import make_train\n",  # algos below the trainer
        "ppo_jax.algos.a2c": "def f():\n    from ppo_jax.config import TrainConfig\n",  # algos below config
        "ppo_jax.config": "from ppo_jax.presets import preset\n",
        "ppo_jax.core.trainer": "from ppo_jax.host.files import write_atomic\n",
        "ppo_jax.host.loop": "from ppo_jax.tools import plot\n",
        "ppo_jax.tools.scoring": "from ppo_jax.cli import parse_command\n",
        "envs.wrappers": "from ppo_jax import TrainConfig\n",  # through the API: resolved to config
        "envs.base": "import ppo_jax\ndef f(c):\n    return ppo_jax.train(c)\n",  # to host.run
        "ppo_jax.host.run": "from ppo_jax import evaluate\n",  # the lazy command module
    }
    for name, source in upward.items():
        assert upward_imports({name: imports(name, source)}), f"{name}: {source}"
    downward = {
        "ppo_jax.algos.ppo": "from ppo_jax.core import losses\n",
        "ppo_jax.core.trainer": "from ppo_jax import algos\nfrom ppo_jax.config import TrainConfig\n",
        "ppo_jax.tools.export": "import ppo_jax\nv = ppo_jax.__version__\n",
        "ppo_jax.train": "import ppo_jax\nppo_jax.evaluate\n",
    }
    for name, source in downward.items():
        assert not upward_imports({name: imports(name, source)}), f"{name}: {source}"


def test_no_layer_takes_names_through_the_public_api():
    wrong = through_the_api(GRAPH)
    assert not wrong, "\n".join(wrong)


def test_a_name_taken_through_the_public_api_is_found():
    # host.loop may import the config, but not as the API's re-export (the layer rule passes it)
    for source in (
        "from ppo_jax import TrainConfig\n",
        "import ppo_jax\ndef f():\n    return ppo_jax.TrainConfig\n",
        "import ppo_jax as api\napi.TrainConfig\n",
        "import ppo_jax\n",  # the whole package
    ):
        graph = {"ppo_jax.host.loop": imports("ppo_jax.host.loop", source)}
        assert through_the_api(graph), source
        assert not upward_imports(graph) or source == "import ppo_jax\n"
    fine = "from ppo_jax import algos\nimport ppo_jax\nv = ppo_jax.__version__\nppo_jax.algos.get\n"
    assert not through_the_api({"ppo_jax.host.loop": imports("ppo_jax.host.loop", fine)})
    # the commands are the API's own layer
    assert not through_the_api({"ppo_jax.train": imports("ppo_jax.train", "from ppo_jax import TrainConfig\n")})


def _sources() -> dict[str, str]:
    """Every module of the packages, the scripts and the examples."""
    paths = [*MODULES.values(), *sorted((ROOT / "scripts").glob("*.py")), *sorted((ROOT / "examples").glob("*.py"))]
    return {str(p.relative_to(ROOT)): p.read_text() for p in paths}


def test_no_module_or_function_is_longer_than_the_limit():
    sources = _sources()
    long = long_modules(sources) + long_functions(sources)
    assert not long, "\n".join(long)


def test_a_module_or_a_function_over_the_limit_is_found():
    at, over = "x = 1\n" * MAX_LINES, "x = 1\n" * (MAX_LINES + 1)
    assert long_modules({"ppo_jax/host/fake.py": over}) == [f"ppo_jax/host/fake.py: {MAX_LINES + 1} lines"]
    assert not long_modules({"ppo_jax/host/fake.py": at})
    body = lambda n: "def f():\n" + "    x = 1\n" * (n - 1)  # noqa: E731  (a function of n lines)
    assert long_functions({"fake.py": body(MAX_FUNCTION_LINES + 1)}) == [f"fake.py:1 f: {MAX_FUNCTION_LINES + 1} lines"]
    assert not long_functions({"fake.py": body(MAX_FUNCTION_LINES)})
    nested = "class A:\n    " + body(MAX_FUNCTION_LINES + 1).replace("\n", "\n    ")
    assert long_functions({"fake.py": nested}) == [f"fake.py:2 f: {MAX_FUNCTION_LINES + 1} lines"]


#: The most characters the two docs a newcomer reads first may hold: the README (what the
#: project is, the quick start, the commands, the API, one results table) and
#: docs/ARCHITECTURE.md (the tree, the layers, one iteration's data path, the rules).
READING = {"README.md": 10_000, "docs/ARCHITECTURE.md": 12_000}


def opening_problem(text: str) -> str | None:
    """Why a doc does not open with prose after its ``# Title`` line and a blank line, or
    None: the first paragraph must say what the doc is for, not be a heading, a table, a
    list, a quote or a code block."""
    lines = text.splitlines()
    if not lines or not lines[0].startswith("# "):
        return "no '# Title' first line"
    if len(lines) < 3 or lines[1].strip():
        return "no blank line after the title"
    first = lines[2].lstrip()
    if not first:
        return "more than one blank line after the title"
    for mark, kind in (("#", "a heading"), ("|", "a table"), ("```", "a code block"), (">", "a quote")):
        if first.startswith(mark):
            return f"opens with {kind}"
    if first[:2] in ("- ", "* ", "+ ") or first.split(" ")[0].rstrip(".)").isdigit():
        return "opens with a list"
    return None


def test_readme_and_architecture_stay_a_reading():
    for name, most in READING.items():
        size = len((ROOT / name).read_text())
        assert size <= most, f"{name}: {size} characters, more than {most}"
    docs = sorted((ROOT / "docs").glob("*.md"))
    assert docs
    wrong = [f"docs/{p.name}: {why}" for p in docs if (why := opening_problem(p.read_text()))]
    assert not wrong, "\n".join(wrong)


def test_a_doc_that_opens_without_prose_is_found():
    assert opening_problem("# T\n\nWhat this doc is for.\n\n## A\n") is None
    for text in (
        "# T\n\n```\npytest\n```\n",
        "# T\n\n## A\n",
        "# T\n\n| a | b |\n",
        "# T\n\n- a\n",
        "# T\n\n1. a\n",
        "# T\nprose\n",
        "T\n\nprose\n",
    ):
        assert opening_problem(text), text
