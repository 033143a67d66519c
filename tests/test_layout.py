"""The code's layout, read with ast (nothing is imported): small modules, no import cycle, and a flight path
(the flight loop, the MAVLink edge, the policy runtime) that pulls in neither the simulator nor torch."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from conftest import REPO_ROOT

PACKAGES = ("mavrl_deploy", "sim_bridge")
# "About 500 lines" (10 % slack): one job per module; a file that grows past this wants splitting by what it does.
MAX_MODULE_LINES = 550
# Modules that must run on the flight computer without the simulator or the training stack.
FLIGHT_PATH = ("mavrl_deploy.flight", "mavrl_deploy.mavlink", "mavrl_deploy.policy")
FORBIDDEN_IN_FLIGHT_PATH = ("sim_bridge", "torch")


def _modules() -> dict[str, Path]:
    """Dotted name -> file of every module of the two packages (a package is its __init__.py)."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO_ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(REPO_ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _type_checking_only(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imported_names(tree: ast.AST, name: str) -> list[str]:
    """Every module name an import statement anywhere in the file names (function-level imports included: they
    run when the function does), with `from X import Y` read as X.Y where that is a module; imports under
    `if TYPE_CHECKING:` are left out (they never run)."""
    package = name if _is_package(name) else name.rpartition(".")[0]
    out: list[str] = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _type_checking_only(child):
                for sub in child.orelse:
                    visit(sub)
                continue
            if isinstance(child, ast.Import):
                out.extend(alias.name for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")
                    base = base[:len(base) - (child.level - 1)]
                    mod = ".".join(base + ([child.module] if child.module else []))
                else:
                    mod = child.module or ""
                out.append(mod)
                out.extend(f"{mod}.{alias.name}" for alias in child.names if f"{mod}.{alias.name}" in MODULES)
            visit(child)

    visit(tree)
    return out


def _graph() -> tuple[dict[str, set[str]], dict[str, set[str]], dict[str, set[str]]]:
    """(our module -> our modules it imports, the same plus the packages whose __init__.py those imports run,
    our module -> top-level names of the other packages it imports). A module's own parent packages are not a
    dependency of the module (a package re-exporting its parts is no cycle), but they do run when it is imported."""
    internal: dict[str, set[str]] = {}
    runtime: dict[str, set[str]] = {}
    external: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        deps: set[str] = set()
        ran: set[str] = set()
        ext: set[str] = set()
        for imported in _imported_names(ast.parse(path.read_text(encoding="utf-8"), str(path)), name):
            top = imported.split(".")[0]
            if top not in PACKAGES:
                if top:
                    ext.add(top)
                continue
            parts = imported.split(".")
            prefixes = [".".join(parts[:i]) for i in range(1, len(parts) + 1)]
            ours = [q for q in prefixes if q in MODULES and q != name]
            if ours:
                deps.add(ours[-1])
            ran.update(ours)
        internal[name] = deps
        runtime[name] = ran
        external[name] = ext
    return internal, runtime, external


INTERNAL, RUNTIME, EXTERNAL = _graph()


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each as a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def _an_edge_path(graph: dict[str, set[str]], start: str, goal_test) -> list[str] | None:
    """The shortest import chain from `start` to a module passing goal_test (breadth first), or None."""
    prev: dict[str, str | None] = {start: None}
    queue = [start]
    while queue:
        v = queue.pop(0)
        if goal_test(v):
            chain = [v]
            while prev[chain[-1]] is not None:
                chain.append(prev[chain[-1]])
            return chain[::-1]
        for w in sorted(graph[v]):
            if w not in prev:
                prev[w] = v
                queue.append(w)
    return None


def test_no_module_is_over_about_500_lines():
    long = {name: n for name, path in MODULES.items()
            if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines (split them by job): " + ", ".join(
        f"{name} ({n})" for name, n in sorted(long.items(), key=lambda kv: -kv[1]))


def test_there_is_no_import_cycle():
    cycles = _cycles(INTERNAL)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_finder_finds_a_cycle():
    # The test above can fail: a two-module and a three-module cycle beside an acyclic part are both found.
    graph = {"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"e"}, "e": {"c"}, "f": {"a"}}
    assert _cycles(graph) == [["a", "b"], ["c", "d", "e"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_import_reader_sees_lazy_relative_and_from_imports(tmp_path):
    src = ("from __future__ import annotations\nfrom typing import TYPE_CHECKING\nimport numpy as np\n"
           "from mavrl_deploy.mavlink import link\nfrom . import frames\n"
           "if TYPE_CHECKING:\n    import torch\n"
           "def f():\n    from sim_bridge.world.model import World\n")
    names = _imported_names(ast.parse(src), "mavrl_deploy.estimator")
    assert "numpy" in names and "mavrl_deploy.mavlink.link" in names and "mavrl_deploy.frames" in names
    assert "sim_bridge.world.model" in names and "torch" not in names
    assert "mavrl_deploy.mavlink.parser" in INTERNAL["mavrl_deploy.mavlink.link"]   # the graph holds the real edges


@pytest.mark.parametrize("root", FLIGHT_PATH)
def test_the_flight_path_imports_neither_the_simulator_nor_torch(root):
    starts = [name for name in MODULES if name == root or name.startswith(root + ".")]
    assert starts, f"{root}: no such module or package"
    for start in starts:
        chain = _an_edge_path(RUNTIME, start, lambda m: m.split(".")[0] == "sim_bridge"
                              or bool(EXTERNAL[m] & set(FORBIDDEN_IN_FLIGHT_PATH)))
        if chain is not None:
            last = chain[-1]
            bad = sorted(EXTERNAL[last] & set(FORBIDDEN_IN_FLIGHT_PATH))
            what = last if last.startswith("sim_bridge") else f"{last} imports {bad}"
            pytest.fail(f"{start} reaches {what}: " + " -> ".join(chain))
