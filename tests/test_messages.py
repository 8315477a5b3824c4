"""Errors that name their cause (issue 33, item 4; docs/faults.md, "Messages"): an exception raised
inside a user's function is re-raised chained, naming the function and keeping JAX's own text;
every controller and inverse-dynamics method checks the servo's shape (l,), the gains' shapes and
signs, and the start (redundant constraints, singular mass matrix) before tracing, each with a
message "<where>: argument '<name>' must be <expected>, got <actual>" (or the quantity's own)."""

import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import _checks as checks
from models_for_tests import G, pendulum

TS = jnp.arange(9.0) * 0.02  # 0.16 s: 9 samples
X0 = 0.6
Q0 = jnp.array([X0, -math.sqrt(1.0 - X0 * X0)])  # on |q| = 1
QD0 = jnp.zeros(2)
SERVO = jaxctc.ServoConstraint(lambda q, t, p: q[:1] - X0)
SCALAR_SERVO = jaxctc.ServoConstraint(lambda q, t, p: q[0] - X0)  # q[0], not q[0:1]: shape ()
TWO_ROW_SERVO = jaxctc.ServoConstraint(lambda q, t, p: q - Q0)  # 2 rows, the pendulum has l = 1 input

CONTROLLERS = {"LagrangeCTC": jaxctc.LagrangeCTC, "DiscretizationCTC": jaxctc.DiscretizationCTC,
               "DerivativeArrayCTC": jaxctc.DerivativeArrayCTC}


def _pendulum_with(forces=None, mass=None, constraints=None, params=None):
    """The test pendulum (2 kg point mass on a 1 m rod, input on x) with one callable replaced."""
    return jaxctc.Model(mass if mass is not None else 2.0 * jnp.eye(2),
                        forces if forces is not None else (lambda q, qd, t, p: jnp.array([0.0, 2.0 * G])),
                        jnp.array([[1.0], [0.0]]),
                        constraints if constraints is not None else (lambda q, t, p: jnp.array([q @ q - 1.0])),
                        params)


def _loop(ctrl, model=None, q0=Q0, **kw):
    return lambda: jaxctc.closed_loop(pendulum() if model is None else model, ctrl, q0, QD0, TS, **kw)


def _ctrl(name, model=None, servo=SERVO, **kw):
    return CONTROLLERS[name](pendulum() if model is None else model, servo, **kw)


def _inverse(servo=SERVO, model=None, method=None):
    return lambda: jaxctc.inverse_dynamics(pendulum() if model is None else model, servo, TS, Q0, QD0,
                                           method=jaxctc.Multipliers() if method is None else method)


# the two identical constraint rows |q|^2 - 1: phi_q (2 x 2) has rank 1 at every q
REDUNDANT = _pendulum_with(constraints=lambda q, t, p: jnp.array([q @ q - 1.0, q @ q - 1.0]))
# M = diag(2, 2 x^2): singular where x = 0 (the start [0, -1] on the circle)
SINGULAR_MASS = _pendulum_with(mass=lambda q, p: jnp.diag(jnp.stack([2.0, 2.0 * q[0] ** 2])))
Q_SINGULAR = jnp.array([0.0, -1.0])

def _three_car_forces(q, qd, t, p):
    """Springs (k = 100, rest length 0.5) between neighbouring cars: C = -(spring forces)."""
    s = 100.0 * (q[1:] - q[:-1] - 0.5)
    return -jnp.array([s[0], s[1] - s[0], -s[1]])


THREE_CARS = jaxctc.Model(jnp.eye(3), _three_car_forces, jnp.array([[0.0], [0.0], [1.0]]))
CAR_TASK = jaxctc.ServoConstraint(lambda q, t, p: q[:1] - 0.1 * t ** 7)

_TRACER_HINT = r"jaxctc traces it with abstract arrays \(no values\)"
_SCALAR = (r"{}: argument 'servo' \(fn = .*<lambda> \(test_messages.py:\d+\)\) must return a vector of shape \(1,\) "
           r"\(one servo-constraint per input, l = 1\), got shape \(\); it returns a scalar: index with a slice, "
           r"q\[2:3\] rather than q\[2\]")
_ROWS = (r"{}: argument 'servo' \(fn = .*\) must return a vector of shape \(1,\) \(one servo-constraint per input\), "
         r"got shape \(2,\): 2 servo-constraints but the model has l = 1 inputs")
_REDUNDANT = (r"{}redundant constraints: the constraint Jacobian phi_q \(2 x 2\) must have full row rank m = 2 at "
              r"q0, got rank 1: constraint row\(s\) 1 depend on the others, so the multipliers are not unique")
_SINGULAR = (r"{} mass\(q0, params\) must be positive definite; its smallest eigenvalue is 0.000e\+00 "
             r"\(largest 2.000e\+00\): it is singular")

#: (call, exception class, regex the message must contain)
MESSAGES = {
    # --- exceptions inside the user's functions: chained, naming the function (see also
    # test_tracer_error_is_chained for __cause__)
    "forces_float_tracer": (
        _loop(jaxctc.LagrangeCTC(pendulum(), SERVO),
              model=_pendulum_with(forces=lambda q, qd, t, p: jnp.array([0.0, 2.0 * G]) * float(q[1] < 0))),
        TypeError, r"^Model: the model's 'forces' function .*<lambda> \(test_messages.py:\d+\), called as "
                   r"forces\(q, qd, t, params\) with q of shape \(2,\), raised ConcretizationTypeError; " + _TRACER_HINT
                   + r".*\nConcretizationTypeError: Abstract tracer value encountered"),
    "mass_if_tracer": (
        lambda: jaxctc.simulate(_pendulum_with(mass=lambda q, p: 2.0 * jnp.eye(2) if q[0] > 0 else jnp.eye(2)),
                                Q0, QD0, TS, jnp.zeros(1)),
        TypeError, r"Model: the model's 'mass' function .*, called as mass\(q, params\) with q of shape \(2,\), "
                   r"raised TracerBoolConversionError; .*\nTracerBoolConversionError: Attempted boolean conversion"),
    "constraints_item_tracer": (
        _inverse(model=_pendulum_with(constraints=lambda q, t, p: jnp.array([q @ q - 1.0 + 0.0 * q[0].item()]))),
        TypeError, r"Model: the model's 'constraints' function .*, called as constraints\(q, t, params\) with q of "
                   r"shape \(2,\), raised ConcretizationTypeError; .*This occurred in the item\(\) method"),
    "forces_params_key": (
        _inverse(model=_pendulum_with(forces=lambda q, qd, t, p: jnp.array([0.0, p["m"] * G]), params={"mass": 2.0})),
        LookupError, r"Model: the model's 'forces' function .*, raised KeyError\.\nKeyError: 'm'"),
    "servo_if_tracer": (
        _inverse(jaxctc.ServoConstraint(lambda q, t, p: q[:1] - (X0 if t < 1.0 else 0.0))),
        TypeError, r"inverse_dynamics: argument 'servo' \(fn = .*<lambda> \(test_messages.py:\d+\)\), called as "
                   r"fn\(q, t, params\) with q of shape \(2,\), raised TracerBoolConversionError; " + _TRACER_HINT),
    # --- the servo's output: a scalar (q[0] for q[0:1]), under each controller and inverse_dynamics
    **{f"servo_scalar_{name}": (_loop(_ctrl(name, servo=SCALAR_SERVO)), ValueError, _SCALAR.format(name))
       for name in CONTROLLERS},
    "servo_scalar_inverse_dynamics": (_inverse(SCALAR_SERVO), ValueError, _SCALAR.format("inverse_dynamics")),
    "servo_scalar_for_task": (lambda: jaxctc.DerivativeArrayCTC.for_task(pendulum(), SCALAR_SERVO, Q0, QD0), ValueError,
                              _SCALAR.format(r"DerivativeArrayCTC\.for_task")),
    "servo_scalar_DerivativeArray": (_inverse(SCALAR_SERVO, method=jaxctc.DerivativeArray()), ValueError,
                                     _SCALAR.format("inverse_dynamics")),
    # --- the servo's row count: 2 servo-constraints for 1 input
    **{f"servo_rows_{name}": (_loop(_ctrl(name, servo=TWO_ROW_SERVO)), ValueError, _ROWS.format(name))
       for name in CONTROLLERS},
    "servo_rows_inverse_dynamics": (_inverse(TWO_ROW_SERVO), ValueError, _ROWS.format("inverse_dynamics")),
    "servo_rows_Discretization": (_inverse(TWO_ROW_SERVO, method=jaxctc.Discretization()), ValueError,
                                  _ROWS.format("inverse_dynamics")),
    # --- the servo's and the model's signatures (at construction, before any trace)
    "servo_signature_qd": (
        lambda: jaxctc.ServoConstraint(lambda q, qd, t, p: q[:1] - X0), TypeError,
        r"ServoConstraint: argument 'fn' must be a callable fn\(q, t, params\) -> \(l,\), got .*<lambda> "
        r"\(test_messages.py:\d+\) with signature \(q, qd, t, p\), which cannot be called with the 3 arguments of "
        r"fn\(q, t, params\); sigma\(q, t\) depends on the position and the time only, not on the velocities"),
    "servo_signature_two": (
        lambda: jaxctc.ServoConstraint(lambda q, t: q[:1] - X0), TypeError,
        r"ServoConstraint: argument 'fn' must be a callable fn\(q, t, params\) -> \(l,\), got .* with signature "
        r"\(q, t\), which cannot be called with the 3 arguments of fn\(q, t, params\)$"),
    "output_signature": (
        lambda: jaxctc.ServoConstraint.output(lambda q: q[:1], lambda t, p: jnp.full(1, X0)), TypeError,
        r"ServoConstraint.output: argument 'h' must be a callable h\(q, params\) -> \(l,\), got .* with signature \(q\)"),
    "coordinates_signature": (
        lambda: jaxctc.ServoConstraint.coordinates(jnp.array([[1.0], [0.0]]), lambda t: jnp.full(1, X0)), TypeError,
        r"ServoConstraint.coordinates: argument 'qc_ref' must be a callable qc_ref\(t, params\) -> \(l,\), got .* "
        r"with signature \(t\)"),
    "forces_signature": (
        lambda: _pendulum_with(forces=lambda q, qd, t: jnp.zeros(2)), TypeError,
        r"Model: argument 'forces' must be a callable forces\(q, qd, t, params\) -> \(n,\), got .* with signature "
        r"\(q, qd, t\), which cannot be called with the 4 arguments of forces\(q, qd, t, params\)"),
    "mass_signature": (
        lambda: _pendulum_with(mass=lambda q: jnp.eye(2)), TypeError,
        r"Model: argument 'mass' must be a callable mass\(q, params\) -> \(n, n\), got .* with signature \(q\)"),
    "inputs_signature": (
        lambda: jaxctc.Model(jnp.eye(2), lambda q, qd, t, p: jnp.zeros(2), lambda q, t, p: jnp.ones((2, 1))),
        TypeError, r"Model: argument 'inputs' must be a callable inputs\(q, params\) -> \(n, l\), got .* with "
                   r"signature \(q, t, p\)"),
    "constraints_signature": (
        lambda: _pendulum_with(constraints=lambda q, p: q @ q - 1.0), TypeError,
        r"Model: argument 'constraints' must be a callable constraints\(q, t, params\) -> \(m,\), got .* with "
        r"signature \(q, p\)"),
    # --- gains of the wrong shape (l = 1 input, m = 1 constraint)
    "lagrange_k_beta_shape": (
        _loop(_ctrl("LagrangeCTC", k_beta=jnp.array([100.0, 100.0, 100.0]))), ValueError,
        r"LagrangeCTC: argument 'k_beta' must be a scalar, a \(1,\) vector or a \(1, 1\) matrix \(one per "
        r"servo-constraint, l = 1 inputs\), got shape \(3,\)"),
    "lagrange_alpha_shape": (
        _loop(_ctrl("LagrangeCTC", alpha=jnp.ones(2))), ValueError,
        r"LagrangeCTC: argument 'alpha' must be a scalar, a \(1,\) vector or a \(1, 1\) matrix \(one per "
        r"geometric constraint, m = 1\), got shape \(2,\)"),
    "multipliers_k_alpha_shape": (
        _inverse(method=jaxctc.Multipliers(k_alpha=jnp.eye(2))), ValueError,
        r"Multipliers: argument 'k_alpha' must be a scalar, a \(1,\) vector or a \(1, 1\) matrix .*, got shape \(2, 2\)"),
    "discretization_kp_shape": (
        _loop(_ctrl("DiscretizationCTC", kp=jnp.array([100.0, 100.0]))), ValueError,
        r"DiscretizationCTC: argument 'kp' must be a scalar, a \(1,\) vector \(one per servo-constraint, l = 1 "
        r"inputs\), got shape \(2,\)"),
    "discretization_kd_matrix": (
        _loop(_ctrl("DiscretizationCTC", kd=jnp.full((1, 1), 20.0))), ValueError,
        r"DiscretizationCTC: argument 'kd' must be a scalar, a \(1,\) vector \(.*\), got shape \(1, 1\)"),
    "derivative_array_gains_vector": (
        _loop(_ctrl("DerivativeArrayCTC", gains=jnp.array([100.0, 20.0]))), ValueError,
        r"DerivativeArrayCTC: argument 'gains' must be a sequence of l = 1 coefficient vectors \(K_i0, ..., "
        r"K_i,r_i-1; one per servo-constraint\) or an \(l, r\) array, got an array of shape \(2,\)"),
    "derivative_array_gains_rows": (
        _loop(_ctrl("DerivativeArrayCTC", gains=[(100.0, 20.0), (100.0, 20.0)])), ValueError,
        r"DerivativeArrayCTC: argument 'gains' must be a sequence of l = 1 coefficient vectors .*, got 2 entries"),
    "derivative_array_gains_r_i": (
        _loop(_ctrl("DerivativeArrayCTC", gains=[(100.0, 20.0, 1.0)], relative_degree=(2,))), ValueError,
        r"DerivativeArrayCTC: argument 'gains' must have r_i = \(2,\) entries per output \(the relative degrees\), "
        r"got \(3,\)"),
    "derivative_array_beta_shape": (
        _loop(_ctrl("DerivativeArrayCTC", beta=jnp.full((1, 1), 10.0))), ValueError,
        r"DerivativeArrayCTC: argument 'beta' must be a scalar, a \(1,\) vector \(one per geometric constraint, "
        r"m = 1\), got shape \(1, 1\)"),
    "derivative_array_bandwidth_shape": (
        _loop(_ctrl("DerivativeArrayCTC", bandwidth=jnp.array([20.0]))), ValueError,
        r"DerivativeArrayCTC: argument 'bandwidth' must be a scalar, got shape \(1,\)"),
    "plant_beta_shape": (
        _loop(jaxctc.LagrangeCTC(pendulum(), SERVO), model=jaxctc.Plant(pendulum(), beta=jnp.ones(3))), ValueError,
        r"closed_loop: plant: argument 'beta' must be a scalar, a \(1,\) vector or a \(1, 1\) matrix \(one per "
        r"geometric constraint, m = 1\), got shape \(3,\)"),
    # --- signs
    "derivative_array_bandwidth_zero": (_loop(_ctrl("DerivativeArrayCTC", bandwidth=0.0)), ValueError,
                                        r"DerivativeArrayCTC: argument 'bandwidth' must be > 0, got 0.0"),
    "derivative_array_bandwidth_negative": (_loop(_ctrl("DerivativeArrayCTC", bandwidth=-20.0)), ValueError,
                                            r"DerivativeArrayCTC: argument 'bandwidth' must be > 0, got -20.0"),
    "derivative_array_gain_negative": (
        _loop(_ctrl("DerivativeArrayCTC", gains=[(-100.0, 20.0)])), ValueError,
        r"DerivativeArrayCTC: argument 'gains' must be > 0 \(the coefficients of a stable polynomial\), "
        r"got \[-100.0, 20.0\] for output 0"),
    "derivative_array_gain_array_negative": (
        _loop(_ctrl("DerivativeArrayCTC", gains=jnp.array([[100.0, -20.0]]), relative_degree=(2,))), ValueError,
        r"DerivativeArrayCTC: argument 'gains' must be > 0 .*, got \[100.0, -20.0\] for output 0"),
    "derivative_array_alpha_negative": (_loop(_ctrl("DerivativeArrayCTC", alpha=-1.0)), ValueError,
                                        r"DerivativeArrayCTC: argument 'alpha' must be >= 0, got -1.0"),
    "discretization_kd_negative": (_loop(_ctrl("DiscretizationCTC", kd=jnp.array([-20.0]))), ValueError,
                                   r"DiscretizationCTC: argument 'kd' must be > 0, got \[-20.0\]"),
    # --- redundant constraints at the start (was: "tangential, rcond nan" / "see no input" / SINGULAR)
    **{f"redundant_{name}": (_loop(_ctrl(name, model=REDUNDANT), model=REDUNDANT), ValueError,
                             _REDUNDANT.format("closed_loop: ")) for name in CONTROLLERS},
    "redundant_controller_model": (_loop(_ctrl("LagrangeCTC", model=REDUNDANT)), ValueError,
                                   _REDUNDANT.format("LagrangeCTC: argument 'model': ")),
    "redundant_inverse_dynamics": (_inverse(model=REDUNDANT), ValueError, _REDUNDANT.format("inverse_dynamics: ")),
    "redundant_derivative_array": (_inverse(model=REDUNDANT, method=jaxctc.DerivativeArray()), ValueError,
                                   _REDUNDANT.format("inverse_dynamics: ")),
    # --- a mass matrix singular at the start (plant's, controller's)
    "singular_mass_start": (_loop(_ctrl("LagrangeCTC", servo=jaxctc.ServoConstraint(lambda q, t, p: q[:1])),
                                  model=SINGULAR_MASS, q0=Q_SINGULAR),
                            ValueError, _SINGULAR.format(r"closed_loop: the mass matrix")),
    "singular_mass_controller": (
        _loop(_ctrl("DiscretizationCTC", model=SINGULAR_MASS, servo=jaxctc.ServoConstraint(lambda q, t, p: q[:1])),
              q0=Q_SINGULAR),
        ValueError, _SINGULAR.format(r"DiscretizationCTC: the mass matrix of argument 'model',")),
    "singular_mass_inverse_dynamics": (
        lambda: jaxctc.inverse_dynamics(SINGULAR_MASS, jaxctc.ServoConstraint(lambda q, t, p: q[:1]), TS, Q_SINGULAR,
                                        QD0, method=jaxctc.Multipliers()),
        ValueError, _SINGULAR.format(r"inverse_dynamics: the mass matrix")),
    # --- DiscretizationCTC on an input of relative degree 6 (a chain of three unit cars joined by
    # springs, force on the last, output the first: u reaches x1 through x3'' -> x2'' -> x1'', two
    # derivatives per car, so sigma^(6) is the first to see it; derived by hand)
    "discretization_relative_degree_6": (
        lambda: jaxctc.closed_loop(THREE_CARS, jaxctc.DiscretizationCTC(THREE_CARS, CAR_TASK), jnp.array([0.0, 0.5, 1.0]),
                                   jnp.zeros(3), TS),
        ValueError, r"DiscretizationCTC: input 'u0' reaches the task only through derivative 6 of sigma "
                    r"\(relative degree 6 > 4\): the one-step inversion is unstable .*use DerivativeArrayCTC"),
}


@pytest.mark.parametrize("case", list(MESSAGES))
def test_message(case):
    call, error, pattern = MESSAGES[case]
    with pytest.raises(error) as info:
        call()
    assert re.search(pattern, str(info.value), re.S), f"{pattern!r}\nnot in\n{info.value}"


@pytest.mark.parametrize("body, jax_error", [
    (lambda q: float(q[0]), "ConcretizationTypeError"),
    (lambda q: 1.0 if q[0] > 0 else 0.0, "TracerBoolConversionError"),
    (lambda q: q[0].item(), "ConcretizationTypeError"),
], ids=["float", "if", "item"])
def test_tracer_error_is_chained(body, jax_error):
    """A tracer error in the forces: a TypeError (the built-in class of JAX's tracer errors) that
    names 'forces' and keeps JAX's message, raised from JAX's exception (was AttributeError: 'str'
    object has no attribute '_error_repr', from rebuilding JAX's class with a string)."""
    model = _pendulum_with(forces=lambda q, qd, t, p: jnp.array([0.0, 2.0 * G]) * body(q))
    with pytest.raises(TypeError) as info:
        jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, SERVO), Q0, QD0, TS)
    e = info.value
    assert isinstance(e.__cause__, getattr(jax.errors, jax_error)), type(e.__cause__)
    assert str(e).startswith("Model: the model's 'forces' function ") and f"raised {jax_error}" in str(e)
    assert str(e.__cause__) in str(e)  # JAX's own message, whole


def test_servo_error_is_chained():
    """The same for the servo's function, under a controller: named as the controller's argument."""
    servo = jaxctc.ServoConstraint(lambda q, t, p: q[:1] - float(t))
    with pytest.raises(TypeError, match=r"^DerivativeArrayCTC: argument 'servo' \(fn = .*\), called as fn\(q, t, params\)"
                                        r" with q of shape \(2,\), raised ConcretizationTypeError") as info:
        jaxctc.closed_loop(pendulum(), jaxctc.DerivativeArrayCTC(pendulum(), servo), Q0, QD0, TS)
    assert isinstance(info.value.__cause__, jax.errors.ConcretizationTypeError)


def test_signature_check_accepts_args_and_partial():
    """The signature check only explains; it accepts what can be called with the arguments: *args,
    defaults, functools.partial (read through), a callable object, a jitted function."""

    def sigma(q, t, p, offset):
        return q[:1] - offset

    class Servo:
        def __call__(self, q, t, params):
            return q[:1] - X0

    model = pendulum()
    for fn in (lambda *a: a[0][:1] - X0, lambda q, t, p=None, scale=1.0: scale * q[:1] - X0,
               functools.partial(sigma, offset=X0), Servo(), jax.jit(lambda q, t, p: q[:1] - X0)):
        servo = jaxctc.ServoConstraint(fn)
        assert checks.controller_task(jaxctc.LagrangeCTC(model, servo), Q0, 0.0, "LagrangeCTC").l == 1
    jaxctc.Model(2.0 * jnp.eye(2), functools.partial(lambda q, qd, t, p, g: jnp.array([0.0, 2.0 * g]), g=G),
                 jnp.array([[1.0], [0.0]]), lambda *a: jnp.array([a[0] @ a[0] - 1.0])).dims(Q0)


def test_singular_mass_mid_run_is_named():
    """A mass matrix that becomes singular during the run, M = diag(2, 2 (x - 0.55)), as x goes
    from 0.6 to below 0.55: the failure names the step and says that the mass matrix is not
    positive definite at the state of that step (was only SINGULAR's or TANGENTIAL's generic text,
    TANGENTIAL suggesting another controller); the status texts mention the mass matrix."""
    model = _pendulum_with(mass=lambda q, p: jnp.diag(jnp.stack([2.0, 2.0 * (q[0] - 0.55)])))
    servo = jaxctc.ServoConstraint(lambda q, t, p: q[:1] - (X0 - t))
    ctrl = jaxctc.LagrangeCTC(model, servo)
    roll = jaxctc.closed_loop(model, ctrl, Q0, QD0, TS, throw=False)
    first = int(np.flatnonzero(np.asarray(roll.status))[0])
    w = np.linalg.eigvalsh(np.asarray(model.M(roll.q[first])))  # the note's claim, from the state itself
    assert w[0] < 0 and float(roll.q[first, 0]) < 0.55
    with pytest.raises(jaxctc.SolverError, match=rf"closed_loop failed at step {first}: .* Note: the mass matrix "
                                                 rf"mass\(q, params\) at the state of step {first} must be positive "
                                                 rf"definite; its smallest eigenvalue is {w[0]:.3e} "):
        jaxctc.closed_loop(model, ctrl, Q0, QD0, TS)
    for code in (jaxctc.Status.SINGULAR, jaxctc.Status.TANGENTIAL):
        assert "mass matrix M(q)" in code.explanation
