"""The package's shape, read from its source (docs/architecture.md): the layers, import cycles,
what the library never imports, and the names only one package may branch on.

Each rule is a checker of source text or of an import graph, and each checker has a self-test
that plants a violation and sees it reported, and sees nothing in a clean version: a rule that
cannot fail checks nothing. Everything is read with ``ast``; only the agent names come from the
registry (``agents.AGENTS``, which imports no agent module).

Every import counts, the ones inside functions too: a lazy import still ties two modules.
"""

import ast
import functools
from pathlib import Path

import pytest

from wavefront_rl import agents

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "wavefront_rl"
ROOT = PACKAGE.name

#: The layers, bottom to top: a module imports only from its own layer and the ones below.
#: Every package and module directly under src/wavefront_rl is placed here (a new one fails
#: ``test_every_package_has_a_layer`` until it is); a name placed here that does not exist is
#: harmless. ``__init__`` is the package's own ``__init__.py`` (``EnvParams``,
#: ``load_policy``, the Gymnasium registrations), which nothing in the package imports.
LAYERS = (
    "_version",      # the version string, for any layer to record
    "_checks",       # the one-line ValueError helpers of every configuration
    "optics",
    "env",
    "networks",      # the networks agents/ and estimators/ share (a new package: its name here)
    "agents",
    "estimators",
    "runs",
    "bench",
    "studies",
    "reproduction",
    "__init__",
    "cli",
    "__main__",      # ``python -m wavefront_rl``, if it is ever added
)

#: The packages that only the command line (and ``__main__``) imports, each beside itself.
TOP_ONLY = ("cli", "reproduction", "studies")

#: The mirror kinds (``EnvParams.dm``, ``dm_basis``): only optics/ may ask a mirror its kind.
MIRROR_KINDS = frozenset({"gaussian", "zernike"})
MIRROR_KIND_FIELDS = frozenset({"dm", "dm_basis"})


# --------------------------------------------------------------------------------------------
# Reading the source
# --------------------------------------------------------------------------------------------


def _module_name(path: Path, package: Path = PACKAGE) -> str:
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _parse(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _imports(name: str, source: str, is_package: bool, modules) -> set[str]:
    """The modules of ``modules`` that module ``name`` (its ``source``) imports: ``from X
    import y`` counts as ``X.y`` when that is a module, else as ``X``;
    ``importlib.import_module("X")`` of a written name counts as an import of ``X``."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            targets = [f"{origin}.{a.name}" if f"{origin}.{a.name}" in modules else origin
                       for a in node.names]
        elif (isinstance(node, ast.Call) and _last_name(node.func) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)):
            targets = [node.args[0].value]
        else:
            continue
        out |= {t for t in targets if t in modules and t != name}
    return out


@functools.cache
def _graph() -> dict[str, set[str]]:
    """The package's import graph (read once; the tests that plant edges copy it)."""
    modules = _modules()
    return {name: _imports(name, path.read_text(), path.name == "__init__.py", modules)
            for name, path in modules.items()}


def _layer(module: str) -> str:
    """The entry of :data:`LAYERS` that ``module`` belongs to."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _in(module: str, layer: str) -> bool:
    return _layer(module) == layer


def _last_name(node) -> str | None:
    """``x`` for ``x`` and for ``a.b.x``; ``None`` for anything else."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return node.attr
    return None


def _constants(node) -> list:
    """The constants ``node`` is, or holds as a tuple, list or set display."""
    items = node.elts if isinstance(node, (ast.Tuple, ast.List, ast.Set)) else [node]
    return [i.value for i in items if isinstance(i, ast.Constant)]


# --------------------------------------------------------------------------------------------
# The rules, each a function of a graph or of source text
# --------------------------------------------------------------------------------------------


def _cycle(graph: dict) -> list | None:
    """One import cycle of ``graph``, or ``None``."""
    state: dict = {}
    stack: list = []

    def visit(n):
        state[n] = "open"
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == "open":
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = "done"
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def _unplaced(modules, layers=LAYERS) -> list[str]:
    """The packages and top-level modules of ``modules`` that ``layers`` does not place."""
    return sorted({_layer(m) for m in modules} - set(layers))


def _climbs(graph: dict, layers=LAYERS) -> list[tuple[str, str]]:
    """The imports ``(importer, imported)`` of ``graph`` from a layer into one above it."""
    rank = {layer: i for i, layer in enumerate(layers)}
    return sorted((a, b) for a, deps in graph.items() for b in deps
                  if rank.get(_layer(b), -1) > rank.get(_layer(a), len(layers)))


def _importers(graph: dict, layer: str) -> dict[str, list[str]]:
    """Who imports ``layer`` that may not: anything but the layer itself, the command line and
    ``__main__``."""
    allowed = {layer, "cli", "__main__"}
    found = {a: sorted(b for b in deps if _in(b, layer))
             for a, deps in graph.items() if _layer(a) not in allowed}
    return {a: bs for a, bs in found.items() if bs}


def _agent_module_imports(graph: dict) -> dict[str, list[str]]:
    """Imports of an agent's own modules (``agents.ppo``, ``agents.offpolicy`` and its
    submodules, ...) from outside ``agents/``: the rest of the package reaches an agent through
    the registry and protocol of ``wavefront_rl.agents`` alone."""
    registry = f"{ROOT}.agents"
    found = {a: sorted(b for b in deps if b.startswith(registry + "."))
             for a, deps in graph.items() if not _in(a, "agents")}
    return {a: bs for a, bs in found.items() if bs}


def _aliases(tree: ast.Module) -> dict[str, str]:
    """Local names bound by ``from X import y as z`` in ``tree``: ``{"z": "y"}``."""
    return {a.asname: a.name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
            for a in node.names if a.asname}


def _agent_name_uses(source: str, names, config_classes) -> list[str]:
    """Where ``source`` tells agents apart by name: a string of ``names`` (the registered agent
    names) compared (``==``, ``!=``, ``in``, ``is``, ...), used as a dict key (a display or
    ``dict(name=...)``) or as a ``case`` pattern; ``DEFAULT_AGENT`` compared or matched;
    ``isinstance`` / ``issubclass`` of (or a comparison with) one of ``config_classes``, the
    agents' configuration classes, under whatever local name they were imported as. One
    ``"line N: what"`` per offending expression, in line order."""
    tree = ast.parse(source)
    aliases = _aliases(tree)
    is_config = lambda n: aliases.get(_last_name(n), _last_name(n)) in config_classes
    is_default = lambda n: _last_name(n) == "DEFAULT_AGENT"
    named = lambda n: [c for c in _constants(n) if c in names]
    found = set()
    for node in ast.walk(tree):
        what = None
        if isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            what = next((f"compares {hit[0]!r}" for hit in map(named, sides) if hit), None) or next(
                (f"compares {_last_name(s)}" for s in sides if is_default(s) or is_config(s)), None)
        elif isinstance(node, ast.Dict):
            keys = [c for k in node.keys if k is not None for c in named(k)]
            what = keys and f"a dict keyed by {keys[0]!r}"
        elif isinstance(node, ast.Call) and _last_name(node.func) == "dict":
            keys = [k.arg for k in node.keywords if k.arg in names]
            what = keys and f"a dict keyed by {keys[0]!r}"
        elif isinstance(node, ast.Call) and _last_name(node.func) in ("isinstance", "issubclass"):
            classes = node.args[1:2]
            if classes and isinstance(classes[0], ast.Tuple):
                classes = classes[0].elts
            hits = [_last_name(c) for c in classes if is_config(c)]
            what = hits and f"{_last_name(node.func)}(..., {hits[0]})"
        elif isinstance(node, ast.MatchValue) and (named(node.value) or is_default(node.value)):
            what = f"case {ast.unparse(node.value)}"
        elif isinstance(node, ast.MatchMapping):
            keys = [c for k in node.keys for c in named(k)]
            what = keys and f"case {{{keys[0]!r}: ...}}"
        elif isinstance(node, ast.MatchClass) and is_config(node.cls):
            what = f"case {_last_name(node.cls)}(...)"
        if what:
            found.add((node.lineno, what))
    return [f"line {line}: {what}" for line, what in sorted(found)]


def _mirror_kind_uses(source: str, kinds=MIRROR_KINDS, fields=MIRROR_KIND_FIELDS) -> list[str]:
    """Where ``source`` asks a mirror its kind: ``dm`` or ``dm_basis`` (a name or an attribute)
    in an ``==``, ``!=``, ``in`` or ``not in`` comparison, or matched; a mirror kind's name
    (``"gaussian"``, ``"zernike"``) compared with or matched against anything that names a
    mirror's kind (a name holding ``dm``, ``mirror``, ``kind`` or ``basis``: ``likelihood ==
    "gaussian"`` is another Gaussian), or used as a dict key. One ``"line N: what"`` per
    offending expression, in line order."""
    kind_like = lambda node: (_last_name(node) in fields or any(
        w in (_last_name(node) or "").lower() for w in ("dm", "mirror", "kind", "basis")))
    found = set()
    tree = ast.parse(source)
    matched = {id(case.pattern) for node in ast.walk(tree) if isinstance(node, ast.Match)
               and kind_like(node.subject) for case in node.cases}
    for node in ast.walk(tree):
        what = None
        if isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            equality = any(isinstance(op, (ast.Eq, ast.NotEq, ast.In, ast.NotIn)) for op in node.ops)
            asked = [_last_name(s) for s in sides if _last_name(s) in fields]
            hits = ([c for s in sides for c in _constants(s) if c in kinds]
                    if any(kind_like(s) for s in sides) else [])
            what = (f"compares {asked[0]}" if asked and equality
                    else f"compares {hits[0]!r}" if hits else None)
        elif isinstance(node, ast.Match) and _last_name(node.subject) in fields:
            what = f"match {_last_name(node.subject)}"
        elif (isinstance(node, ast.MatchValue) and id(node) in matched
              and any(c in kinds for c in _constants(node.value))):
            what = f"case {ast.unparse(node.value)}"
        elif isinstance(node, ast.Dict):
            keys = [c for k in node.keys if k is not None for c in _constants(k) if c in kinds]
            what = keys and f"a dict keyed by {keys[0]!r}"
        if what:
            found.add((node.lineno, what))
    return [f"line {line}: {what}" for line, what in sorted(found)]


def _agent_config_classes() -> dict[str, set[str]]:
    """The configuration classes of each registered agent module, read from agents/: what the
    module binds as ``Config`` (``class Config``, ``Config = X``, ``import X as Config``) and
    every class of agents/ whose name ends in ``Config``."""
    modules = _modules()
    defined = {node.name for name, path in modules.items() if _in(name, "agents")
               for node in ast.walk(_parse(path))
               if isinstance(node, ast.ClassDef) and node.name.endswith("Config")}
    out = {}
    for module in {a.module.__name__ for a in agents.AGENTS.values()}:
        tree = _parse(modules[module])
        bound = {node.name for node in tree.body
                 if isinstance(node, ast.ClassDef) and node.name == "Config"}
        bound |= {node.value.id for node in tree.body if isinstance(node, ast.Assign)
                  and isinstance(node.value, ast.Name)
                  and any(_last_name(t) == "Config" for t in node.targets)}
        bound |= {name for local, name in _aliases(tree).items() if local == "Config"}
        out[module] = bound | defined
    return out


AGENT_NAMES = frozenset(agents.AGENTS)
CONFIG_CLASSES = frozenset().union(*_agent_config_classes().values())


def _offenders(check, *, outside: str) -> dict[str, list[str]]:
    """``check(source)`` of every module outside the layer ``outside``, where it found any."""
    found = {name: check(path.read_text()) for name, path in _modules().items()
             if not _in(name, outside)}
    return {name: hits for name, hits in found.items() if hits}


# --------------------------------------------------------------------------------------------
# The readers and checkers catch what they claim (planted violations)
# --------------------------------------------------------------------------------------------


def test_the_graph_reader_sees_the_package_and_its_imports():
    """Not an empty graph: every module, and known edges of every kind of import."""
    graph = _graph()
    assert len(graph) == len(list(PACKAGE.rglob("*.py"))) > 50
    assert sum(map(len, graph.values())) > 100
    assert f"{ROOT}.optics.instrument" in graph[f"{ROOT}.env.core"]
    assert f"{ROOT}.runs.config" in graph[f"{ROOT}.runs.trainer"]
    assert f"{ROOT}.agents" in graph[f"{ROOT}.runs.config"]  # from .. import agents
    assert f"{ROOT}.runs.executors" in graph[f"{ROOT}.runs.sweep"]  # a lazy import
    assert f"{ROOT}.env.params" in graph[ROOT]  # the package's own __init__
    modules = {f"{ROOT}.agents", f"{ROOT}.agents.ppo", f"{ROOT}.runs", f"{ROOT}.runs.x",
               f"{ROOT}.runs.y"}
    planted = ("import numpy\nfrom . import y\nfrom ..agents import get, ppo\n"
               "def f():\n    importlib.import_module('wavefront_rl.runs.y')\n")
    assert _imports(f"{ROOT}.runs.x", planted, False, modules) == {
        f"{ROOT}.runs.y", f"{ROOT}.agents", f"{ROOT}.agents.ppo"}


def test_the_cycle_finder_finds_a_planted_cycle():
    graph = _graph()
    planted = {**graph, f"{ROOT}.runs.config": graph[f"{ROOT}.runs.config"] | {f"{ROOT}.runs.trainer"}}
    assert _cycle(planted) is not None
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_a_new_package_is_unplaced_until_it_has_a_layer():
    modules = [ROOT, f"{ROOT}.cli", f"{ROOT}.optics", f"{ROOT}.optics.zernike"]
    assert _unplaced(modules) == []
    assert _unplaced([*modules, f"{ROOT}.plugins", f"{ROOT}.plugins.x", f"{ROOT}.tools"]) == [
        "plugins", "tools"]


def test_the_climb_checker_finds_an_upward_import():
    o, e, r = f"{ROOT}.optics.dm", f"{ROOT}.env.core", f"{ROOT}.runs.policy"
    assert _climbs({o: set(), e: {o}, r: {e, o}}) == []
    assert _climbs({o: {e}, e: {o}, r: {e, f"{ROOT}.cli"}}) == [(o, e), (r, f"{ROOT}.cli")]
    assert _climbs({f"{ROOT}.runs.a": {f"{ROOT}.runs.b"}}) == []  # within a layer


@pytest.mark.parametrize("layer", TOP_ONLY)
def test_the_importer_checker_finds_a_library_import_of_a_top_layer(layer):
    top = f"{ROOT}.{layer}" if layer == "cli" else f"{ROOT}.{layer}.x"
    clean = {f"{ROOT}.cli": {top}, f"{ROOT}.__main__": {top}, f"{ROOT}.runs.policy": set()}
    assert _importers(clean, layer) == {}
    planted = {**clean, f"{ROOT}.runs.policy": {top}, f"{ROOT}.bench.train": {top}}
    assert _importers(planted, layer) == {f"{ROOT}.runs.policy": [top], f"{ROOT}.bench.train": [top]}


def test_the_agent_module_checker_finds_an_import_of_an_agent_module():
    modules = {f"{ROOT}.agents", f"{ROOT}.agents.ppo", f"{ROOT}.agents.offpolicy",
               f"{ROOT}.agents.offpolicy.update", f"{ROOT}.runs.config", f"{ROOT}.bench.train"}
    sources = {
        f"{ROOT}.agents.ppo": "from .offpolicy import update\n",  # inside agents/: allowed
        f"{ROOT}.runs.config": "from .. import agents\nfrom ..agents import get\n",
        f"{ROOT}.bench.train": "from ..agents import AGENTS\n",
    }
    graph = lambda srcs: {n: _imports(n, s, False, modules) for n, s in srcs.items()}
    assert _agent_module_imports(graph(sources)) == {}
    planted = {**sources,
               f"{ROOT}.runs.config": "from ..agents.ppo import PPOConfig\n",
               f"{ROOT}.bench.train": "def f():\n    import wavefront_rl.agents.offpolicy.update\n"}
    assert _agent_module_imports(graph(planted)) == {
        f"{ROOT}.runs.config": [f"{ROOT}.agents.ppo"],
        f"{ROOT}.bench.train": [f"{ROOT}.agents.offpolicy.update"]}


AGENT_NAME_VIOLATIONS = {
    "equal": 'if cfg.agent == "naf":\n    pass\n',
    "not equal": 'ok = "ppo" != cfg.agent\n',
    "in a tuple": 'ok = cfg.agent in ("sac", "td3")\n',
    "is": 'ok = cfg.agent is "ppo"\n',
    "a dict key": 'SECTIONS = {"ppo": 1, "other": 2}\n',
    "dict()": "SECTIONS = dict(ppo=1)\n",
    "a case": 'match cfg.agent:\n    case "ppo":\n        pass\n',
    "a case of several": 'match cfg.agent:\n    case "td3" | "sac":\n        pass\n',
    "DEFAULT_AGENT compared": "if cfg.agent != agents.DEFAULT_AGENT:\n    pass\n",
    "DEFAULT_AGENT matched": "match cfg.agent:\n    case agents.DEFAULT_AGENT:\n        pass\n",
    "isinstance": "from ..agents.ppo import PPOConfig\nok = isinstance(cfg, PPOConfig)\n",
    "isinstance of a tuple": "ok = isinstance(cfg, (int, ppo.PPOConfig))\n",
    "isinstance of an alias": "from ..agents.ppo import PPOConfig as P\nok = isinstance(cfg, P)\n",
    "type compared": "ok = type(cfg) is PPOConfig\n",
    "a class pattern": "match cfg:\n    case PPOConfig():\n        pass\n",
}


@pytest.mark.parametrize("kind", AGENT_NAME_VIOLATIONS)
def test_the_agent_name_checker_finds_a_planted_branch(kind):
    found = _agent_name_uses(AGENT_NAME_VIOLATIONS[kind], {"ppo", "td3", "sac", "naf"}, {"PPOConfig"})
    assert found, kind


def test_the_agent_name_checker_passes_registry_lookups():
    clean = ("agent = agents.get(cfg.agent)\nname = cfg.agent or agents.DEFAULT_AGENT\n"
             'run = train(agent="naf")\nrows = {a.name: a.summary for a in agents.AGENTS.values()}\n'
             "ok = isinstance(cfg, agent.config_class) and cfg.section == 'ppo_like'\n"
             'log("ppo") if cfg.agent else None\n')
    assert _agent_name_uses(clean, {"ppo", "td3", "sac", "naf"}, {"PPOConfig"}) == []


def test_the_agent_names_and_config_classes_come_from_the_registry():
    """Every registered agent is checked for, and each agent module's configuration class is
    found (``Config`` bound to a class of its module)."""
    assert AGENT_NAMES == set(agents.names()) and agents.DEFAULT_AGENT.name in AGENT_NAMES
    for module, classes in _agent_config_classes().items():
        assert classes - {"Config"}, module


MIRROR_KIND_VIOLATIONS = {
    "dm ==": 'if p.dm == "gaussian":\n    pass\n',
    "dm !=": "if p.dm != kind:\n    pass\n",
    "dm in": 'ok = params.dm in KINDS\n',
    "a bare dm": "def f(dm):\n    return dm == other\n",
    "dm_basis ==": "ok = p.dm_basis == basis\n",
    "dm_basis !=": 'ok = env.dm_basis != "frequency"\n',
    "a kind compared": 'ok = mirror.kind == "zernike"\n',
    "a kind in a tuple": 'ok = kind in ("gaussian", "xinetics")\n',
    "a kind matched": 'match kind:\n    case "gaussian":\n        pass\n',
    "dm matched": "match p.dm:\n    case _:\n        pass\n",
    "a dict keyed by kinds": 'MAKERS = {"zernike": f, "gaussian": g}\n',
}


@pytest.mark.parametrize("kind", MIRROR_KIND_VIOLATIONS)
def test_the_mirror_kind_checker_finds_a_planted_branch(kind):
    assert _mirror_kind_uses(MIRROR_KIND_VIOLATIONS[kind]), kind


def test_the_mirror_kind_checker_passes_asking_the_mirror():
    clean = ('m = make_mirror(p)\nbasis = m.basis if m is not None else None\n'
             'p = p.replace(dm="gaussian")\nok = p.dm is None\nname = f"{p.dm}"\n'
             'CHOICES = ("zernike", "gaussian")\nok = likelihood == "gaussian"\n'
             'match likelihood:\n    case "gaussian":\n        pass\n')
    assert _mirror_kind_uses(clean) == []


# --------------------------------------------------------------------------------------------
# The rules on the package
# --------------------------------------------------------------------------------------------


def test_every_package_has_a_layer():
    """A package (or top-level module) added under src/wavefront_rl is placed in
    :data:`LAYERS` before the layer checks can say anything about it."""
    assert _unplaced(_modules()) == []


def test_no_import_cycle():
    assert _cycle(_graph()) is None


def test_no_layer_imports_upwards():
    """optics < env < networks < agents < estimators < runs < bench < studies < reproduction
    < cli (:data:`LAYERS`): no import upwards."""
    assert _climbs(_graph()) == []


@pytest.mark.parametrize("layer", TOP_ONLY)
def test_the_library_never_imports_the_layers_on_top(layer):
    """Only the command line (which serves all) and ``__main__`` import ``cli``, the paper's
    reproduction or the project's studies; nothing else imports the command line at all."""
    assert _importers(_graph(), layer) == {}


def test_no_agent_module_is_imported_outside_agents():
    """Outside ``agents/`` an agent is reached through the registry and protocol of
    ``wavefront_rl.agents`` (``agents.get(name)``), never by importing its module."""
    assert _agent_module_imports(_graph()) == {}


def test_no_agent_name_branch_outside_agents():
    """Outside ``agents/`` nothing tells agents apart by name or configuration class."""
    check = lambda source: _agent_name_uses(source, AGENT_NAMES, CONFIG_CLASSES)
    assert _offenders(check, outside="agents") == {}


def test_no_mirror_kind_branch_outside_optics():
    """Outside ``optics/`` a mirror is asked what it does (its basis, commands, fitting
    limit), never its kind."""
    assert _offenders(_mirror_kind_uses, outside="optics") == {}


def test_importing_the_package_imports_no_zeromq():
    """``wavefront_rl/Bench-v0`` is registered by name: ZeroMQ and h5py load only when a bench
    environment is made."""
    import subprocess
    import sys

    code = "import sys, wavefront_rl; print(sorted(m for m in ('zmq', 'h5py') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
