"""The layers, read off the source: scots_core imports no service, worker, HTTP, SQL or Ray code, its modules
import one another without a circle (function-level imports included), and `scots-client` imports no server
code."""

from __future__ import annotations

import ast
from pathlib import Path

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
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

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
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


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
