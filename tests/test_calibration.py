"""Calibration of the statuses (issue 33, item 2): the fast subset of docs/calibration.py's table.

Every inverse-dynamics method and controller on every reference problem at h = 16 and 4 ms over
the long horizon (the move, then nine times as long at rest; 40 T at 16 ms, so that its grid has
the 4 ms grid's length and the two cells share one compiled program), plus 1 and 0.25 ms on the
short problems (`cal.suite_cells`).  Per cell: no sample says SUCCESS with a true error above
rtol (silent wrong; a controller's samples whose errors shrink at first order in h are a
sampling lag, listed apart: docs/calibration.md), and the run does not raise when every sample
is within rtol / 3 (run-level false alarm).  The exact
answers are computed in NumPy / SciPy (docs/calibration.py), independently of jaxctc.

The cells that today's code fails are strict xfails naming the measured figures (issue 33); a fix
that makes one pass turns it into an XPASS failure: remove its entry from `KNOWN` then.
``python docs/calibration.py`` writes the full table (docs/calibration.md).
"""

import importlib.util
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load():
    """docs/calibration.py as a module (registered first: its dataclasses look their module up)."""
    name = "jaxctc_docs_calibration"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / "calibration.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


cal = _load()

#: (problem, method, h) -> reason: the suite's cells that today's code fails (strict xfails), with the
#: figures measured by docs/calibration.py (true error: relative, see docs/calibration.md; rtol =
#: 0.01).  ``python docs/calibration.py --known`` prints this table from a fresh run.
KNOWN: dict = {}


def _cells():
    for problem, method, h in cal.suite_cells():
        marks = ()
        if (problem, method, h) in KNOWN:
            marks = pytest.mark.xfail(strict=True, reason="issue 33: " + KNOWN[(problem, method, h)])
        yield pytest.param(problem, method, h, marks=marks, id=f"{problem}-{method}-{h * 1e3:g}ms")


@pytest.fixture(scope="module")
def problems():
    """The reference problems, built once for the module: the model and task callables are the same
    objects in every cell, so each compiled program is built once (jit caches on them)."""
    built = {}

    def get(name):
        if name not in built:
            built[name] = cal.PROBLEMS[name]()
        return built[name]

    return get


@pytest.mark.parametrize("problem, method, h", list(_cells()))
def test_calibrated(problems, problem, method, h):
    p = problems(problem)
    c = cal.run_cell(p, method, h)
    assert c.not_applicable is None, c.not_applicable
    where = f"{problem}, {method}, h = {h * 1e3:g} ms: {cal.cell_text(c)}"
    # a refusal is a correct answer only where acceleration-level CTC is impossible (a tangential task)
    # or where DiscretizationCTC's one-step inversion is unstable (an input of relative degree > 4,
    # known by hand for each problem)
    from jaxctc._method.discretization_ctc import MAX_RELATIVE_DEGREE

    unstable = method == "DiscretizationCTC" and p.relative_degree > MAX_RELATIVE_DEGREE
    assert c.refused is None or unstable or (p.tangential and method in ("Multipliers", "LagrangeCTC")), \
        f"{where}: {c.refused}"
    assert c.refused is not None or not unstable, f"{where}: DiscretizationCTC must refuse relative degree > 4"
    assert c.silent_wrong == 0, f"{where}: {c.silent_wrong} samples SUCCESS with a true error above rtol"
    assert not c.run_false_alarm, f"{where}: flagged although every sample is within rtol/3 (run-level false alarm)"


def test_the_move_is_c6():
    """The harness' move: s(0) = 0, s(1) = 1, degree 13, derivatives 1..6 zero at both ends (the
    three-car chain needs p^(6)); its JAX form matches the NumPy one."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    s = cal.S13
    assert s(0.0) == 0.0 and s(1.0) == 1.0 and s.degree() == 13
    assert all(abs(s.deriv(k)(x)) < 1e-9 for k in range(1, 7) for x in (0.0, 1.0))
    ts = np.linspace(-0.1, 0.6, 15)
    ref = {"A": jnp.asarray(0.2), "T": jnp.asarray(0.5)}
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda t: cal.move(t, ref))(jnp.asarray(ts))),
                               cal.move_np(ts, 0.2, 0.5), rtol=0, atol=1e-15)
