"""The package's shape: no import cycle in jaxctc/ or bench/, no module over ~500 lines.

The import graph is read from the source (every ``import`` and ``from ... import`` statement,
also those inside functions: a lazy import that closes a cycle is still a cycle).  An edge goes
to the module named, or to ``package.name`` when that is a module; the implicit import of a
module's parent packages is not an edge (every module would then depend on ``jaxctc``).
"""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
MAX_LINES = 500


def _modules(top: str) -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted((ROOT / top).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _edges(name: str, path: pathlib.Path, known: set[str]) -> set[str]:
    is_pkg = path.name == "__init__.py"
    package = name.split(".") if is_pkg else name.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in known}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for a in node.names:
                full = f"{mod}.{a.name}"
                if full in known:
                    out.add(full)
                elif mod in known:
                    out.add(mod)
    out.discard(name)
    return out


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component with more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _graph(*tops: str) -> dict[str, set[str]]:
    mods = {}
    for top in tops:
        mods.update(_modules(top))
    known = set(mods)
    return {name: _edges(name, path, known) for name, path in mods.items()}


def test_cycle_detector_finds_a_cycle():
    """The detector itself: a lazy import closing a loop is a cycle."""
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(g) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_in_jaxctc_or_bench():
    graph = _graph("jaxctc", "bench")
    assert "jaxctc._method.base" in graph and graph["jaxctc._method.multipliers"]  # the walk found modules
    assert _cycles(graph) == []


def test_no_module_over_500_lines():
    long = {str(p.relative_to(ROOT)): n for p in (ROOT / "jaxctc").rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def test_import_changes_no_jax_setting_and_x64_off_is_a_clear_error():
    """`import jaxctc` leaves JAX's x64 mode as it was; an entry point called with x64 off raises
    jaxctc.Float64Error saying how to switch it on (a fresh process: this one has x64 on)."""
    import json
    import os
    import subprocess
    import sys

    script = (
        "import json, jax\n"
        "import jaxctc\n"
        "before = bool(jax.config.jax_enable_x64)\n"
        "ex = jaxctc.models.get('crane')\n"
        "import jax.numpy as jnp\n"
        "try:\n"
        "    jaxctc.closed_loop(ex.model, jaxctc.LagrangeCTC(ex.model, ex.servo), ex.q0, ex.qd0, jnp.linspace(0.0, 0.01, 3))\n"
        "    err = None\n"
        "except jaxctc.Float64Error as e:\n"
        "    err = str(e)\n"
        "print(json.dumps(dict(before=before, err=err)))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_ENABLE_X64", "JAXCTC_DISABLE_X64")}
    out = subprocess.run([sys.executable, "-c", script], env=dict(env, JAX_PLATFORMS="cpu"), capture_output=True,
                         text=True, timeout=300, cwd=str(ROOT))
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["before"] is False
    assert res["err"] is not None and "closed_loop: jaxctc computes in float64" in res["err"]
    assert 'jax.config.update("jax_enable_x64", True)' in res["err"]
