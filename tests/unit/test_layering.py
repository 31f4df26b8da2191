"""The import layering, read from the sources: every import statement of every module counts,
at module level, under `if TYPE_CHECKING:` or inside a function.

- the RL core (worker.rl) imports nothing of the service (server, the job runner, the live
  view) nor its web, database or viewer libraries;
- the store (server.db, models, queue, files, settings) imports, of the project, only the
  store: neither the API (server.api, app, deps, live_proxy, schemas, specs, ...) nor the worker;
- no two modules of the project import each other, directly or through others. A cycle hidden
  in a function-local import is still one: it means a piece lives in the wrong module.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("server", "worker", "migrations")

RL_CORE = "worker.rl"
RL_CORE_MAY_NOT_IMPORT = (
    "server",
    "worker.cli",
    "worker.context",
    "worker.jobs",
    "worker.live",
    "worker.runner",
    "alembic",
    "fastapi",
    "sqlalchemy",
    "starlette",
    "uvicorn",
    "viser",
)
STORE = ("server.db", "server.models", "server.jobqueue", "server.files", "server.settings")
STORE_MAY_NOT_IMPORT = ("worker", "fastapi", "starlette", "uvicorn", "viser")
"""Besides every module of `server` outside the store."""


@dataclass(frozen=True)
class Import:
    source: str
    """The importing module."""
    target: str
    """The imported module (a project module when the import names one)."""
    line: int

    def __str__(self) -> str:
        return f"{self.source} (line {self.line}) imports {self.target}"


def project_modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


MODULES = project_modules()


def _absolute(module: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
    for _ in range(node.level - 1):
        package = package.rpartition(".")[0]
    return f"{package}.{node.module}" if node.module else package


def imports_of(module: str) -> list[Import]:
    """Every import in the module's source, wherever it stands. `from a import b` names a.b
    when that is a project module (a submodule), else a."""
    tree = ast.parse(MODULES[module].read_text(), filename=str(MODULES[module]))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [Import(module, a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(module, node)
            for a in node.names:
                sub = f"{base}.{a.name}"
                found.append(Import(module, sub if sub in MODULES else base, node.lineno))
    return found


def within(name: str, prefixes: tuple[str, ...] | str) -> bool:
    prefixes = (prefixes,) if isinstance(prefixes, str) else prefixes
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_the_rl_core_imports_nothing_of_the_service() -> None:
    core = [m for m in MODULES if within(m, RL_CORE)]
    assert len(core) > 10, "the RL core was not found"
    bad = [i for m in core for i in imports_of(m) if within(i.target, RL_CORE_MAY_NOT_IMPORT)]
    assert not bad, "the RL core imports the service:\n" + "\n".join(map(str, bad))


def test_the_store_imports_neither_the_api_nor_the_worker() -> None:
    assert all(m in MODULES for m in STORE)

    def forbidden(target: str) -> bool:
        api = within(target, "server") and target != "server" and not within(target, STORE)
        return api or within(target, STORE_MAY_NOT_IMPORT)

    bad = [i for m in STORE for i in imports_of(m) if forbidden(i.target)]
    assert not bad, "the store imports the API or the worker:\n" + "\n".join(map(str, bad))


def import_graph() -> dict[str, dict[str, Import]]:
    """Project module -> {imported project module: the first such import}."""
    graph: dict[str, dict[str, Import]] = {m: {} for m in MODULES}
    for m in MODULES:
        for i in imports_of(m):
            if i.target in MODULES and i.target != m:
                graph[m].setdefault(i.target, i)
    return graph


def cycles(graph: dict[str, dict[str, Import]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles() -> None:
    graph = import_graph()
    found = cycles(graph)
    lines = [
        f"{' <-> '.join(c)}: " + "; ".join(str(graph[a][b]) for a in c for b in c if b in graph[a])
        for c in found
    ]
    assert not found, "import cycles:\n" + "\n".join(lines)


def test_the_cycle_finder_finds_a_cycle() -> None:
    a, b, c = (Import(x, y, 1) for x, y in (("a", "b"), ("b", "c"), ("c", "a")))
    graph = {"a": {"b": a}, "b": {"c": b}, "c": {"a": c}, "d": {"a": a}}
    assert cycles(graph) == [["a", "b", "c"]]
