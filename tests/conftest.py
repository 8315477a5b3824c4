"""Test configuration: float64 and strict dtype promotion for every test."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

# One persistent XLA compilation cache for the whole test session (a fresh folder per session,
# shared through the environment by pytest-xdist workers, the command-line subprocesses and the
# notebook kernels): identical computations traced from different closures (every
# `models.get(...)` builds new model functions) or in different processes compile once.  A build
# cache only: the tests still trace and run everything.
if "JAXCTC_TEST_CACHE" not in os.environ:
    import tempfile

    os.environ["JAXCTC_TEST_CACHE"] = tempfile.mkdtemp(prefix="jaxctc-test-xla-cache-")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ["JAXCTC_TEST_CACHE"])
os.environ.setdefault("JAXCTC_CACHE_DIR", os.environ["JAXCTC_TEST_CACHE"])
# every compile is cached, not only those above JAX's 1 s default (as the command line does)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# Every program of the session (the tests' own jax.jit, eager operations, the command-line
# subprocesses and the notebook kernels) compiles with the XLA options of jaxctc's own entry
# points (jaxctc.COMPILER_OPTIONS: XLA's classic CPU loop emitters), not only those jaxctc
# compiles at top level: about a third less compile time; results agree to round-off.
# tests/test_structure.py::test_compiler_options_top_level_only checks the library's own path.
from jaxctc._config import COMPILER_OPTIONS, add_xla_flags  # noqa: E402 (after the cache settings)

add_xla_flags(COMPILER_OPTIONS)
# The test session's programs are built at LLVM's lowest optimisation level (XLA's
# --xla_backend_optimization_level=0; users get XLA's default): XLA's semantics are the same (no
# fast-math at any level), the build about half the XLA compile time, the run about 3x slower,
# and the tests build far more programs than they run steps.  The suite's own check that this
# changes no result: tests/test_structure.py::test_test_session_build_level_changes_no_result
# (the same programs at the default level, in a subprocess, agree to 1e-12).
add_xla_flags(TEST_SESSION_XLA_FLAGS := {"xla_backend_optimization_level": 0})

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import jaxctc  # noqa: E402,F401


def pytest_configure(config):
    """Keep the order of `pytest_collection_modifyitems` below for pytest-xdist's scheduler (its
    default orders the groups by their number of tests, which sends the long single-test groups,
    the notebooks and the benchmark smoke run, last: one worker then idles while the other
    finishes them)."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist's ``--dist loadgroup`` (the README's test command), the tests of one
    module run in one worker, so a module-scoped fixture (a compiled function shared by the
    module's tests) is built once.  Independent heavy tests are their own groups, so they spread
    over the workers: each notebook (its own kernel) and the slow command-line runs.  The groups
    are handed out longest first (as far as that is known before running): the slow single-test
    groups (notebooks, benchmark smoke run, the two-process run, slow command-line runs), then
    the modules by their number of tests, so that the end of the run is made of short groups."""
    import collections

    import pytest

    group = {}
    for item in items:
        mod = getattr(item, "module", None)
        name = mod.__name__ if mod is not None else item.nodeid
        alone = name.endswith("test_notebooks") or (name.endswith("test_cli") and item.get_closest_marker("slow"))
        group[item.nodeid] = item.nodeid if alone else name
        item.add_marker(pytest.mark.xdist_group(group[item.nodeid]))
    size = collections.Counter(group.values())
    first = {}
    for i, item in enumerate(items):
        g = group[item.nodeid]
        heavy = size[g] == 1 and item.get_closest_marker("slow") is not None
        first.setdefault(g, (0 if heavy else 1, 0 if heavy else -size[g], i))
    items.sort(key=lambda item: first[group[item.nodeid]])
