"""The layering rules, read from the source's imports (docs/developing.md, "The layers and their rules").

``pipeline`` imports no ``app``; inside ``app`` every import points down the layers of
APP_LAYERS; nothing imports ``app.commands`` but the CLI (and the tests of the commands);
the client side (CLIENT_MODULES) imports nothing of the server; nothing outside
``tests/`` imports ``tests``; no code edits ``sys.path`` (the benches and tests
import the installed package); services and ``pipeline`` import no web framework; and
no import circle runs through ``app`` or ``pipeline``.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Every Python file of the repository that is ours (not the virtualenv, not build output).
SOURCE_DIRS = ("app", "pipeline", "bench", "migrations", "tests", "docs")
#: The layers of ``app``, lowest first: a module imports only from its own unit or a lower one.
#: app.platforms, the registry of crowd platforms, is data every layer reads (core's headers too).
APP_LAYERS = ("app.platforms", "app.core", "app.models", "app.study_media", "app.rendering", "app.services", "app.api",
              "app.modes", "app.main", "app.commands", "app.cli")
#: The client side: synthetic participants, a server in a subprocess, a throwaway PostgreSQL.
#: They speak to the server over HTTP (or start it) and import none of it.
CLIENT_MODULES = ("app.crowd_client", "app.live_server", "app.throwaway_postgres")


def python_files(*dirs: str) -> list[Path]:
    return sorted(p for d in dirs for p in (ROOT / d).rglob("*.py") if ".venv" not in p.parts)


def imported_modules(path: Path) -> list[str]:
    """The absolute module names ``path`` imports (``from a.b import c`` gives ``a.b`` and ``a.b.c``)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names += [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
    return names


def is_app(module: str) -> bool:
    return module == "app" or module.startswith("app.")


def unit_of(module: str) -> str:
    """``app.services.export`` -> ``app.services``; ``pipeline.study`` -> ``pipeline``."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "app" and len(parts) > 1 else parts[0]


def module_of(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_the_helpers_read_imports_and_units(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("import a.b\nfrom c.d import e\nfrom . import f\n\ndef g():\n    import h\n")
    assert imported_modules(source) == ["a.b", "c.d", "c.d.e", "h"]
    assert [is_app(m) for m in ("app", "app.core", "appdirs")] == [True, True, False]
    assert [unit_of(m) for m in ("app.services.export", "app.cli", "app", "pipeline.replay.report")] == [
        "app.services", "app.cli", "app", "pipeline"]


def test_every_unit_of_app_has_its_place():
    # a new subpackage or top-level module of app/ must be placed in the layers or on the
    # client side, or the layer rules would not check it
    units = {unit_of(module_of(p)) for p in python_files("app")} - {"app"}
    assert units - set(APP_LAYERS) - set(CLIENT_MODULES) == set()
    assert set(APP_LAYERS) | set(CLIENT_MODULES) <= units  # and none of them is stale


def test_pipeline_never_imports_app():
    offenders = [f"{p.relative_to(ROOT)}: {m}" for p in python_files("pipeline") for m in imported_modules(p)
                 if is_app(m)]
    assert offenders == []


def test_app_imports_point_down_the_layers():
    """No upward arrow in app/: e.g. a service never imports a route, the app or a command."""
    rank = {unit: i for i, unit in enumerate(APP_LAYERS)}
    offenders = []
    for path in python_files("app"):
        source = unit_of(module_of(path))
        for module in imported_modules(path):
            target = unit_of(module)
            if source in rank and target in rank and rank[target] > rank[source]:
                offenders.append(f"{path.relative_to(ROOT)}: {module}")
    assert offenders == []


def test_nothing_imports_app_commands_but_the_cli():
    """The web layer, the services and the benches never depend on the CLI layer (issue #15);
    only the tests of the commands import them."""
    offenders = [f"{p.relative_to(ROOT)}: {m}" for p in python_files("app", "pipeline", "bench", "migrations", "docs")
                 if unit_of(module_of(p)) not in ("app.commands", "app.cli")
                 for m in imported_modules(p) if unit_of(m) == "app.commands"]
    assert offenders == []


def test_the_client_side_imports_nothing_of_the_server():
    """The synthetic participants speak HTTP; so the benches and simulate-crowd measure the server, not a shortcut."""
    offenders = [f"{p.relative_to(ROOT)}: {m}"
                 for p in python_files("app") if module_of(p) in CLIENT_MODULES
                 for m in imported_modules(p)
                 if is_app(m) and unit_of(m) not in CLIENT_MODULES]
    assert offenders == []


def test_nothing_outside_tests_imports_tests():
    offenders = [f"{p.relative_to(ROOT)}: {m}" for p in python_files("app", "pipeline", "bench", "migrations", "docs")
                 for m in imported_modules(p) if unit_of(m) == "tests"]
    assert offenders == []


def test_no_code_edits_sys_path():
    """The benches and the tests import the installed package; none puts a directory on sys.path."""
    offenders = []
    for path in python_files(*SOURCE_DIRS):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            target = node.value if isinstance(node, ast.Attribute) else None
            if (isinstance(node, ast.Attribute) and node.attr == "path" and isinstance(target, ast.Name)
                    and target.id == "sys"):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert offenders == []


def import_graph(*packages: str) -> dict[str, set[str]]:
    """Module -> the modules of ``packages`` it imports, anywhere in it (also inside functions), except
    under ``if TYPE_CHECKING:`` (annotations only, never run). ``from a import b`` with ``a.b`` a
    module counts as importing ``a.b``."""
    modules = {module_of(p): p for p in python_files(*packages)}
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        type_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                     and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
        deps: set[str] = set()
        for node in ast.walk(tree):
            if id(node) in type_only:
                continue
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                subs = [f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in modules]
                deps.update(subs if len(subs) == len(node.names) else [node.module, *subs])
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while (w := stack.pop()) != v:
                component.append(w)
            if component:
                circles.append(sorted([v, *component]))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(circles)


def test_import_circles_are_found():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"f"}, "f": {"e"}, "g": set()}
    assert import_circles(graph) == [["a", "b", "c"], ["e", "f"]]


def test_no_import_circles_in_app_or_pipeline():
    """Each module can be read, and imported, after the ones it uses (app/rendering had two circles)."""
    assert import_circles(import_graph("app", "pipeline")) == []


def test_services_and_pipeline_import_no_web_framework():
    """A service is called by a route, a command or a test alike: it takes and returns data, not requests."""
    offenders = [f"{p.relative_to(ROOT)}: {m}" for p in python_files("app/services", "pipeline")
                 for m in imported_modules(p) if m.split(".")[0] in ("fastapi", "starlette")]
    assert offenders == []
