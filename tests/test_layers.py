"""The layers, read off the source: scots_core imports no service, worker, HTTP, SQL or Ray code, its modules
import one another without a circle (function-level imports included), and `scots-client` imports no server
code."""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).parents[1]


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at module level or inside a function."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def _graph(package: str) -> dict[str, set[str]]:
    files = {_module_name(p): p for p in (ROOT / package).rglob("*.py")}
    return {name: {m for m in _imports(p) if m in files and m != name} for name, p in files.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The groups of modules that import one another in a circle (strongly connected, more than one)."""
    g = nx.DiGraph([(a, b) for a, deps in graph.items() for b in deps])
    return [sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1]


def test_the_core_has_no_import_circle():
    graph = _graph("scots_core")
    assert len(graph) > 30 and graph["scots_core.evaluate"]  # the graph was read
    assert _cycles(graph) == []
    assert "scots_core.evaluate" not in graph["scots_core.expert"]  # the oracle's rollout lives in evaluate


def test_the_core_imports_no_service_worker_http_sql_or_ray_code():
    banned = ("service", "workers", "ray", "fastapi", "sqlalchemy", "alembic", "httpx", "uvicorn")
    for path in (ROOT / "scots_core").rglob("*.py"):
        bad = sorted(m for m in _imports(path) if m.split(".")[0] in banned)
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_the_client_imports_no_server_code():
    own = {
        m for m in _imports(ROOT / "service" / "client.py") if m.split(".")[0] in ("service", "workers", "scots_core")
    }
    assert own == set(), own
    for heavy in ("fastapi", "sqlalchemy", "ray", "torch"):
        assert heavy not in {m.split(".")[0] for m in _imports(ROOT / "service" / "client.py")}


def _room(module: str) -> str:
    """service.jobs.plans.train -> jobs; service.settings -> settings; the package itself -> ''."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_the_service_rooms_import_downward_only():
    """service.db imports no other room, service.jobs only the database, the local harness no server code:
    the API sits on the job domain, which sits on the database."""
    graph = _graph("service")
    assert {"service.db.repo", "service.jobs.pipeline", "service.api.app", "service.local.demo"} <= set(graph)
    allowed = {
        "db": set(),
        "jobs": {"db", "settings"},
        "local": set(),
        "api": {"db", "jobs", "dashboard", "settings", ""},
    }
    seen = set()
    for module, deps in graph.items():
        room = _room(module)
        if room in allowed:
            foreign = {_room(d) for d in deps} - {room} - allowed[room]
            assert not foreign, f"{module} imports the rooms {sorted(foreign)}"
            seen.add(room)
    assert seen == set(allowed)
    assert _cycles(graph) == []
