"""The package's imports point down only (docs/design.md, 'Layers'): no module imports a
higher layer, and neither packages nor modules form an import cycle; no command builds on
another command's module; nothing in the repository cites a document a clone lacks.

Every ``import`` statement counts, module-level or inside a function (a deferred import is a
dependency all the same); only imports under ``if TYPE_CHECKING:`` are skipped.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import vote_ctrl

ROOT = Path(vote_ctrl.__file__).parent

# Lower numbers are lower layers; a module may import its own package or a lower layer.
LAYERS: dict[str, int] = {
    "__init__": 0,
    "errors": 0,
    "resources": 0,
    "schema": 0,
    "config": 0,
    "timing": 0,
    "chunks": 0,
    "ensemble": 0,
    "progress": 0,
    "paths": 0,
    "robot": 1,
    "datasets": 1,  # other stacks' dataset formats (numpy and pyarrow only)
    "control": 2,
    "policy": 2,
    "drivers": 2,
    "runtime": 3,
    "runlog": 4,
    "record": 4,
    "sim": 5,
    "report": 5,
    "serve": 5,
    "app": 6,
    "emulate": 6,
    "hw": 7,
    "bench": 8,
    "cli": 9,
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(path: Path, module: str) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("vote_ctrl"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, *(node.module.split(".") if node.module else [])])
            else:
                target = node.module or ""
            if target.startswith("vote_ctrl"):
                out.add(target)
                out.update(f"{target}.{a.name}" for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return out


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = {d for d in _imports(path, name) if d in modules and d != name}
        graph[name] = deps
    return graph


def _top(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _is_settings(module: str) -> bool:
    """A package's configuration sections (``<package>.settings``): collected by
    vote_ctrl.config (layer 0), so they are layer 0 wherever they live."""
    return module.rsplit(".", 1)[-1] == "settings"


def _layer(module: str) -> int:
    return 0 if _is_settings(module) else LAYERS[_top(module)]


def _unit(module: str) -> str:
    """The unit of the package graph: a settings module stands apart from its package."""
    return module if _is_settings(module) else _top(module)


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return [*stack[stack.index(m) :], m]
            if m not in state:
                found = dfs(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = dfs(n)
            if found:
                return found
    return None


def test_every_package_has_a_layer() -> None:
    missing = sorted({_top(m) for m in _graph()} - set(LAYERS))
    assert not missing, f"add these to LAYERS: {missing}"


def test_imports_point_down_only() -> None:
    bad = []
    for mod, deps in _graph().items():
        for dep in deps:
            # a settings module imports layer 0 only, even from its own package
            same = _top(mod) == _top(dep) and not _is_settings(mod)
            if not same and _layer(dep) > _layer(mod):
                bad.append(f"{mod} (layer {_layer(mod)}) imports {dep} (layer {_layer(dep)})")
    assert not bad, "\n".join(sorted(bad))


def test_configuration_loads_no_component() -> None:
    """Collecting every section (vote_ctrl.config) imports none of the heavy libraries the
    components use: a settings module and its packages' __init__ stay light."""
    code = (
        "import sys, vote_ctrl.config\n"
        "heavy = ('torch', 'mujoco', 'pinocchio', 'mink', 'ruckig', 'osqp', 'can', 'cv2')\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & set(heavy)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_no_package_cycle() -> None:
    pkgs: dict[str, set[str]] = {}
    for mod, deps in _graph().items():
        pkgs.setdefault(_unit(mod), set()).update(_unit(d) for d in deps if _unit(d) != _unit(mod))
    assert _cycle(pkgs) is None, f"package import cycle: {' -> '.join(_cycle(pkgs) or [])}"


def test_no_module_cycle() -> None:
    graph = _graph()
    # A package's __init__ re-exporting its modules is not a cycle of behaviour.
    for mod in list(graph):
        graph[mod] = {d for d in graph[mod] if not mod.startswith(d + ".")}
    cycle = _cycle(graph)
    assert cycle is None, f"module import cycle: {' -> '.join(cycle or [])}"


def test_named_boundaries() -> None:
    """The boundaries docs/design.md names: control never imports runtime or sim; policy and
    drivers never import the simulator; the simulated world (sim/) never imports the
    application layer."""
    graph = _graph()
    forbidden = {
        "control": {"runtime", "sim"},
        "policy": {"sim", "runtime"},
        "drivers": {"sim", "runtime"},
        "runtime": {"sim", "bench", "cli"},
        "sim": {"app"},
    }
    bad = [
        f"{m} imports {d}"
        for m, deps in graph.items()
        for d in deps
        if _top(d) in forbidden.get(_top(m), set())
    ]
    assert not bad, "\n".join(sorted(bad))


# The modules that implement one CLI command each: no other command builds on them (what
# commands share lives in app.policy, app.summary, vote_ctrl.record).
COMMAND_MODULES = {
    "vote_ctrl.app.sim",
    "vote_ctrl.app.evaluate",
    "vote_ctrl.app.collect",
    "vote_ctrl.app.export",
    "vote_ctrl.hw.app",
    "vote_ctrl.serve.app",
    "vote_ctrl.emulate.app",
}
# bench loop times the sim command's own episodes (setup and series), and eval's own modules
# (its workers, its sweep files) run sim's episodes and eval's cells: allowed by name
COMMAND_USES = {
    ("vote_ctrl.bench.loop", "vote_ctrl.app.sim"),
    ("vote_ctrl.app.evaluate", "vote_ctrl.app.sim"),
    ("vote_ctrl.app.eval_workers", "vote_ctrl.app.sim"),
    ("vote_ctrl.app.eval_sweep", "vote_ctrl.app.evaluate"),
    ("vote_ctrl.app.sweep_file", "vote_ctrl.app.evaluate"),
}


def command_violations(graph: dict[str, set[str]]) -> list[str]:
    """Imports of a command module from another command's package (cli dispatches to all)."""
    bad = []
    for mod, deps in graph.items():
        if mod == "vote_ctrl.cli" or mod in ("vote_ctrl.app",):
            continue
        for dep in deps & COMMAND_MODULES:
            if mod != dep and (mod, dep) not in COMMAND_USES:
                bad.append(f"{mod} imports the command module {dep}")
    return sorted(bad)


def test_no_command_builds_on_another_commands_module() -> None:
    assert command_violations(_graph()) == []


def test_the_command_rule_would_flag_hw_importing_a_sim_command() -> None:
    graph = _graph()
    graph["vote_ctrl.hw.plans"] = graph["vote_ctrl.hw.plans"] | {"vote_ctrl.app.sim"}
    assert command_violations(graph) == [
        "vote_ctrl.hw.plans imports the command module vote_ctrl.app.sim"
    ]
    assert all(m in graph for m in COMMAND_MODULES), "a command module was renamed"
    assert not any(
        m.startswith("vote_ctrl.sim.") and m.endswith((".app", ".evaluate")) for m in graph
    )


# Documents that live outside the repository (the team's notes): never cited by what ships.
OUTSIDE = re.compile(
    r"\.\./shared|DESIGN\.md|(?<![\w/])(vote-method|latency-methods|async-execution|can-arms|"
    r"can-protocols|remote-protocols|action-spaces|dynamixel|widowx|libraries)\.md"
)


def outside_citations(text: str) -> list[str]:
    """Lines of ``text`` citing a document outside the repository (a ``docs/`` page of the
    same name is inside: ``docs/can-protocols.md`` is fine)."""
    return [line.strip() for line in text.splitlines() if OUTSIDE.search(line)]


def test_nothing_cites_a_document_outside_the_repository() -> None:
    repo = ROOT.parent
    files = [
        *repo.joinpath("vote_ctrl").rglob("*.py"),
        *repo.joinpath("tests").rglob("*.py"),
        *repo.joinpath("robots").rglob("*.toml"),
        *repo.joinpath("robots").rglob("*.xml"),
        *repo.joinpath("sim").rglob("*.*"),
        *repo.joinpath("config").rglob("*.toml"),
        *repo.joinpath("docs").rglob("*.md"),
        repo / "README.md",
    ]
    here = Path(__file__).resolve()
    bad = [
        f"{p.relative_to(repo)}: {line}"
        for p in files
        if p.is_file() and p.resolve() != here and p.suffix in (".py", ".toml", ".xml", ".md")
        for line in outside_citations(p.read_text(errors="replace"))
    ]
    assert not bad, "\n".join(bad)


def test_the_citation_rule_tells_inside_from_outside() -> None:
    # a sample of what is refused, assembled so that this file cites nothing itself
    outside_path = "/".join(("..", "shared", "reference", "can-protocols.md"))
    assert outside_citations(f"Ranges ({outside_path})")
    assert outside_citations("see DESIGN.md section 3")
    assert outside_citations("vote-method.md section 6")
    assert not outside_citations("see docs/vote-method.md, 'Ensemble voting'")
    assert not outside_citations("docs/can-protocols.md and docs/design.md")


def test_the_walk_sees_imports() -> None:
    """The walk itself works: it finds a known import and would flag an upward one."""
    graph = _graph()
    assert "vote_ctrl.ensemble" in graph["vote_ctrl.config"]
    assert "vote_ctrl.control.settings" in graph["vote_ctrl.config"]
    assert _layer("vote_ctrl.hw.settings") == 0 and _layer("vote_ctrl.hw.app") == LAYERS["hw"]
    assert "vote_ctrl.app.sim" in graph["vote_ctrl.cli"]
    assert any(_top(d) == "sim" for d in graph["vote_ctrl.app.sim"])
