"""The package's shape, read from its source: layers, import cycles, agent names (docs/architecture.md).

Every import counts, the ones inside functions too: a lazy import still ties two modules.
"""

import ast
from pathlib import Path

import pytest

from wavefront_rl import agents

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "wavefront_rl"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path, modules: dict) -> set[str]:
    """The package modules that module ``name`` imports (``from X import y`` counts as
    ``X.y`` when that is a module, else as ``X``)."""
    is_package = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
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
        else:
            continue
        out |= {t for t in targets if t in modules and t != name}
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycle(graph: dict) -> list | None:
    """One import cycle of ``graph``, or ``None``."""
    state: dict = {}
    stack: list = []

    def visit(n):
        state[n] = "open"
        stack.append(n)
        for m in sorted(graph[n]):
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


def test_the_graph_reader_sees_imports_and_cycles():
    """The checks below can fail: the reader finds known edges, and a planted cycle."""
    graph = _graph()
    assert "wavefront_rl.runs.config" in graph["wavefront_rl.runs.trainer"]
    assert "wavefront_rl.agents" in graph["wavefront_rl.runs.config"]  # from .. import agents
    assert "wavefront_rl.runs.executors" in graph["wavefront_rl.runs.sweep"]  # a lazy import
    planted = {**graph, "wavefront_rl.runs.config": graph["wavefront_rl.runs.config"]
               | {"wavefront_rl.runs.trainer"}}
    assert _cycle(planted) is not None


def test_no_import_cycle():
    assert _cycle(_graph()) is None


@pytest.mark.parametrize("layer", ["wavefront_rl.reproduction", "wavefront_rl.studies"])
def test_the_library_never_imports_the_layers_on_top(layer):
    """Only the layer itself and the command line (which serves all) import the paper's
    reproduction or the project's studies."""
    offenders = {name: sorted(m for m in deps if m.startswith(layer))
                 for name, deps in _graph().items()
                 if not name.startswith(layer) and name != "wavefront_rl.cli"}
    assert {k: v for k, v in offenders.items() if v} == {}


@pytest.mark.parametrize("layer, below", [
    ("wavefront_rl.optics", ("wavefront_rl.env", "wavefront_rl.agents", "wavefront_rl.estimators",
                             "wavefront_rl.runs", "wavefront_rl.bench")),
    ("wavefront_rl.env", ("wavefront_rl.agents", "wavefront_rl.estimators", "wavefront_rl.runs",
                          "wavefront_rl.bench")),
    ("wavefront_rl.networks", ("wavefront_rl.agents", "wavefront_rl.estimators", "wavefront_rl.runs",
                               "wavefront_rl.bench")),
    ("wavefront_rl.agents", ("wavefront_rl.estimators", "wavefront_rl.runs", "wavefront_rl.bench")),
    ("wavefront_rl.estimators", ("wavefront_rl.agents", "wavefront_rl.runs", "wavefront_rl.bench")),
    ("wavefront_rl.runs", ("wavefront_rl.bench",)),
    ("wavefront_rl.bench", ("wavefront_rl.reproduction",)),
])
def test_lower_layers_do_not_climb(layer, below):
    """optics < env < agents, estimators < runs, bench < reproduction < cli: no import upwards
    (bench/, the testbed, sits beside runs/ and may import it)."""
    for name, deps in _graph().items():
        if name == layer or name.startswith(layer + "."):
            up = sorted(m for m in deps if m.startswith(below))
            assert not up, (name, up)


def _agent_name_comparisons(path: Path) -> list:
    names = set(agents.names())
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Compare):
            continue
        for side in [node.left, *node.comparators]:
            consts = ([side] if isinstance(side, ast.Constant)
                      else list(side.elts) if isinstance(side, (ast.Tuple, ast.List, ast.Set)) else [])
            if any(isinstance(c, ast.Constant) and c.value in names for c in consts):
                found.append(node.lineno)
    return found


def test_no_agent_name_branch_outside_agents(tmp_path):
    """Outside ``agents/`` an agent is reached through ``agents.get(name)``, never by comparing
    its name (the reader does find such comparisons: a planted one)."""
    planted = tmp_path / "planted.py"
    planted.write_text('ok = cfg.algorithm == "naf"\nif name in ("td3", "sac"):\n    pass\n')
    assert _agent_name_comparisons(planted) == [1, 2]
    modules = _modules()
    outside = {n: _agent_name_comparisons(p) for n, p in modules.items()
               if not n.startswith("wavefront_rl.agents")}
    assert {n: lines for n, lines in outside.items() if lines} == {}


def test_importing_the_package_imports_no_zeromq():
    """``wavefront_rl/Bench-v0`` is registered by name: ZeroMQ and h5py load only when a bench
    environment is made."""
    import subprocess
    import sys

    code = "import sys, wavefront_rl; print(sorted(m for m in ('zmq', 'h5py') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
