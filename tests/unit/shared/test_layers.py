"""The house's floors (docs/architecture.md): `der` (the tools) -> services -> shared, never the other way,
no service importing another, and no import loop anywhere, read from the source with ast (imports inside
functions count: a loop deferred to call time is still a loop)."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

from tests.support.paths import REPO as ROOT

pytestmark = pytest.mark.unit

PACKAGES = ("der", "services", "shared")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules `path` imports: `import a.b`, `from a import b` (b a module or a name in a)."""
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                base = ".".join([*anchor, *([node.module] if node.module else [])])
            targets = [base, *(f"{base}.{alias.name}" for alias in node.names)]
        else:
            continue
        for t in targets:
            # the deepest project module the name lies in (a.b.Class -> a.b)
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def import_graph() -> dict[str, set[str]]:
    mods = project_modules()
    return {name: imports_of(name, path, set(mods)) for name, path in mods.items()}


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """Imports that run upward (shared -> services/der, services -> der) or across services."""
    bad = []
    for mod, deps in sorted(graph.items()):
        top = mod.split(".")
        for dep in sorted(deps):
            d = dep.split(".")
            if top[0] == "shared" and d[0] in ("services", "der"):
                bad.append(f"{mod} -> {dep} (shared imports only shared)")
            elif top[0] == "services" and d[0] == "der":
                bad.append(f"{mod} -> {dep} (a service never imports the tools)")
            elif (
                top[0] == "services" and d[0] == "services" and len(top) > 1 and len(d) > 1 and top[1] != d[1]
            ):
                bad.append(f"{mod} -> {dep} (one service imports another)")
    return bad


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as e:
        return list(e.args[1])
    return None


def test_the_checker_sees_loops_and_upward_imports():
    graph = {"shared.a": {"shared.b"}, "shared.b": {"shared.a"}, "services.x.m": {"services.y.n", "der.cli"}}
    assert set(find_cycle(graph)) == {"shared.a", "shared.b"}
    assert find_cycle({"shared.a": {"shared.b"}, "shared.b": set()}) is None
    assert layer_violations({"shared.a": {"services.replay.buffer", "der.cli", "shared.b"}}) == [
        "shared.a -> der.cli (shared imports only shared)",
        "shared.a -> services.replay.buffer (shared imports only shared)",
    ]
    assert len(layer_violations(graph)) == 2


def test_the_checker_resolves_what_a_module_imports(tmp_path):
    known = {"shared.bus.session", "shared.bus", "shared.config"}
    src = tmp_path / "m.py"
    src.write_text(
        "from shared.bus.session import open_session\nimport shared.config\n"
        "def f():\n    from shared import bus\n"
    )
    assert imports_of("services.x", src, known) == {"shared.bus.session", "shared.config", "shared.bus"}


def test_no_import_runs_upward_or_across_services():
    graph = import_graph()
    assert {"der.cli", "services.replay.service", "shared.config"} <= set(graph)
    assert layer_violations(graph) == []


def test_no_import_loop():
    assert find_cycle(import_graph()) is None


def test_shared_holds_no_tools():
    """No command-line tool, plotting or experiment code under shared/: those are der's."""
    clis = [p.name for p in (ROOT / "shared").rglob("*_cli.py")]
    assert clis == []
    graph_text = {
        name: path.read_text() for name, path in project_modules().items() if name.startswith("shared")
    }
    plotting = [name for name, text in graph_text.items() if "matplotlib" in text]
    assert plotting == []
