"""The house's layout: imports run one way (the library, fdrl_jax/ and envs/, imports nothing from
experiments/), no module imports itself back through others, and no module outgrows a file."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fdrl_jax", "envs", "experiments")
MAX_LINES = 400


def _modules() -> dict[str, Path]:
    mods = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return mods


def _imported(module: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The project's modules that `module` imports anywhere in its file (function-level imports too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in mods else node.module
                    for a in node.names}
    # a package's own __init__ is not an edge of its submodules (importing fdrl_jax.x runs it first)
    return {m for m in out if m in mods and m != module and not module.startswith(m + ".")}


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on.discard(component[-1])
            if len(component) > 1:
                found.append(sorted(component))

    for v in edges:
        if v not in index:
            visit(v)
    return found


def test_imports_run_one_way_without_cycles():
    mods = _modules()
    edges = {m: _imported(m, p, mods) for m, p in mods.items()}
    assert "experiments.cells" in edges["experiments.runner"]
    assert "envs.mujoco_host" in edges["envs.mujoco"]  # the graph sees the project's imports
    back = sorted((m, e) for m, es in edges.items() for e in es
                  if m.split(".")[0] in ("fdrl_jax", "envs") and e.split(".")[0] == "experiments")
    assert back == []
    assert _cycles(edges) == []
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]  # the check finds one


def test_no_module_is_over_the_line_budget():
    long = {str(p.relative_to(ROOT)): n for p in _modules().values()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}
