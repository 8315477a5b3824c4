"""Cell sources of the notebooks (see build_notebooks.py).  ("md", text) or ("code", source)."""

COMMON = r'''
%matplotlib inline
import os, time, tempfile, warnings
warnings.filterwarnings("ignore", message="IProgress not found")   # tqdm without ipywidgets
SMALL = os.environ.get("JAXCTC_SMALL") == "1"      # CI sets JAXCTC_SMALL=1: shorter horizons, fewer tasks
OUT = os.environ.get("JAXCTC_NOTEBOOK_OUT") or tempfile.mkdtemp(prefix="jaxctc-nb-")   # files written here, not committed
import numpy as np
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)   # jaxctc computes in float64 (docs/theory.md, section 4B)
import jaxctc
from jaxctc import models, plot
np.set_printoptions(precision=4, suppress=False, linewidth=110)
print("jaxctc", jaxctc.__version__, "| jax", jax.__version__, "| float64:", jax.config.jax_enable_x64, "| SMALL:", SMALL, "| out:", OUT)
'''

# ------------------------------------------------------------------------------------------------
NB1 = [
("md", r'''
# 1. The crane of Fig. 3.1, step by step

This notebook follows the source text (the thesis chapter *Computed torque control of systems with
redundant coordinates*, section 3.1; its equations are restated in `docs/theory.md`) through its worked example: the crane-like
robot of Fig. 3.1 (a planar Acroboter). We build the model, write its task in the three forms of the text,
count degrees of freedom and inputs, check that acceleration-level computed torque control (CTC) is
possible, compute the inverse dynamics, close the loop with a mismatched plant, and watch the mechanism move.

Equation numbers like (3.14) are the text's.
'''),
("code", COMMON),
("md", r'''
## Coordinates (3.13)

The model is written in **natural coordinates**: every body is described by the global positions of some
of its points. The free points are the cable connector $P_2$ and the two ends $P_3$, $P_4$ of the payload
bar; the ceiling anchor $P_1$ is fixed. So

$$ q = [x_2\; z_2\; x_3\; z_3\; x_4\; z_4]^T \qquad (3.13) $$

($z$ up, gravity along $-z$). The mass matrix of the equation of motion (3.1)
$M\ddot q + C(q,\dot q) + \phi_q^T\lambda = H(q)u$ is then **constant**, which is what makes natural
coordinates attractive for CTC.
'''),
("code", r'''
crane = models.get("crane")
model, servo = crane.model, crane.servo
print(crane.description, "\n")
print("coordinates q :", model.names["q"])
print("inputs u      :", model.names["u"])
print("constraints   :", model.names["phi"])
print("q0 =", np.asarray(crane.q0))
print("M (constant) =\n", np.asarray(model.M(crane.q0)))
'''),
("md", r'''
## The geometric constraint (3.14)

The only rigid body with two free points is the payload bar, whose length $L_{34}$ must not change:

$$ \phi(q) = (x_3 - x_4)^2 + (z_3 - z_4)^2 - L_{34}^2 = 0. \qquad (3.14)$$

The cables are not constraints: they are **inputs** (3.15), $u = [F_{12}\; F_{23}\; F_{24}\; F_T]$,
three cable tensions and the fan thrust $F_T$ along the bar. jaxctc derives the Jacobian $\phi_q$ (and the
velocity and acceleration levels (3.25)-(3.26)) by automatic differentiation; we never write them by hand.
'''),
("code", r'''
q0 = crane.q0
print("phi(q0)   =", np.asarray(model.phi(q0, 0.0)))
print("phi_q(q0) =", np.asarray(jax.jacfwd(model.phi)(q0, 0.0)))
H = model.H(q0)
print("H(q0) (columns F12, F23, F24, FT) =\n", np.asarray(H))
'''),
("md", r'''
## Degrees of freedom and underactuation

$n = 6$ coordinates minus $m = 1$ constraint leaves $n - m = 5$ degrees of freedom (the payload has 3, the
connector 2), but there are only $l = 4$ inputs: the crane is **underactuated by one**. A task can therefore
prescribe at most $l = 4$ quantities; the fifth motion (the swing of the connector, roughly) follows from the
dynamics.
'''),
("code", r'''
dims = crane.dims
print(dims, "| DoF =", dims.dof, "| underactuated:", dims.underactuated)
'''),
("md", r'''
## The task in three forms (3.16)-(3.22)

The text prescribes the payload's centre of mass $P_C = (x_C, z_C)$, the height $h_{cc}$ of the connector
above it, and the tilt $\alpha$ of the payload, all following a smooth rest-to-rest reference
(here a $C^4$ polynomial from `start` to `target` in $T$ seconds):

- **general** servo-constraint $\sigma(q, t) = 0$ (3.16);
- **output form** $\sigma = h(q) - p(t)$ with the system outputs $h(q)$ (3.17) and their desired values $p(t)$ (3.18);
- **coordinate form** with selector matrices: controlled coordinates $q_c = S_c^T q = [z_2\; x_3\; z_3\; z_4]$
  (3.19)-(3.20), uncontrolled $q_u = S_u^T q = [x_2\; x_4]$ (3.21), with $q_c^d(t)$ (3.22) obtained from (3.16)
  on $\phi = 0$.

All three describe the same motion: on the constraint manifold and along the reference they vanish together.
'''),
("code", r'''
t_mid = 1.5
# a configuration on the reference at t_mid (connector straight above P_C)
q_mid = crane.extras["configuration"](crane.extras["reference"](t_mid, servo.params), servo.params["L34"])
for name, task in crane.tasks.items():
    print(f"{name:12s} kind={task.kind:12s} sigma(q0, 0) = {np.asarray(task(q0, 0.0))}   "
          f"sigma(q_mid, {t_mid}) = {np.asarray(task(q_mid, t_mid))}")
print("\nS_c^T =\n", crane.extras["Sc"].T, "\nS_u^T =\n", crane.extras["Su"].T)
'''),
("md", r'''
## Can acceleration-level CTC realise the task? The coupling check

Stacking the equation of motion (3.1), the stabilised geometric constraint (3.27) and the stabilised
servo-constraint (3.31) gives one linear system for $(\ddot q, \lambda, u)$ at the measured state. Eliminating
$\ddot q$ and $\lambda$ leaves an $l\times l$ system whose matrix is the **coupling matrix**
$\sigma_q N H$, with $N = M^{-1} - M^{-1}\phi_q^T(\phi_q M^{-1}\phi_q^T)^{-1}\phi_q M^{-1}$. It must be
nonsingular: every input must reach the servo-constraints at acceleration level ("orthogonal realisation",
strong inertial coupling). `jaxctc.coupling` computes it, with scaled singular values and rank.
'''),
("code", r'''
for name, task in crane.tasks.items():
    cp = jaxctc.coupling(model, task, q0)
    print(f"{name:12s} realisation={cp.realisation:11s} rank={int(cp.rank)}  scaled singular values={np.asarray(cp.singular_values)}")
print("\ncoupling matrix (general task):\n", np.asarray(jaxctc.coupling(model, servo, q0).matrix))
'''),
("md", r'''
All three forms are of full rank 4: the task is realisable at acceleration level.

## Inverse dynamics along the task

Before closing the loop, the feed-forward inputs: `inverse_dynamics` solves the DAE (3.1)-(3.3) for $q(t)$,
$\lambda(t)$ and $u(t)$. Here with the derivative array (exact time derivatives of the task by Taylor-mode autodiff,
docs/theory.md section 4D; the two uncontrolled directions are integrated by RK4); `method=jaxctc.Multipliers()` (the
hyper-matrix of section 4A) and `method=jaxctc.Discretization()` (backward Euler, section 4B) give the same inputs up to
their discretisation error.
The plot is labelled with the model's names: $F_{12}$ carries the weight of the whole crane,
$F_{23} \approx F_{24}$ hold the payload, the thrust $F_T$ accelerates it sideways.
'''),
("code", r'''
N_id = 201 if SMALL else 801
ts = jnp.linspace(0.0, crane.t_final, N_id)
t0 = time.perf_counter()
traj = jaxctc.inverse_dynamics(model, servo, ts, q0, crane.qd0, method=jaxctc.DerivativeArray())
print(f"inverse dynamics, {N_id} steps: {time.perf_counter() - t0:.1f} s (compilation included); status max = {int(traj.status.max())}")
print("max |sigma| along the solution:", float(jnp.max(jnp.abs(jax.vmap(servo)(traj.q, traj.t)))))
plot.plot_trajectory(traj, model, which=("q", "u", "lam"), title="crane: inverse dynamics (derivative array)")
'''),
("md", r'''
## Closed loop with `LagrangeCTC`: perturbed start and model mismatch

`LagrangeCTC` solves the extended hyper-matrix at every sample (zero-order hold on $u$) with the
controller's own model, so that the servo error obeys $\ddot\sigma + K_\alpha\dot\sigma + K_\beta\sigma = 0$
(3.31) when the model is exact. To make it interesting the **plant** differs from the controller's model
(payload 10 % heavier, connector 5 % lighter) and the crane **starts off the reference**: the payload is displaced
by 3 cm and the connector by 5 cm, projected back onto $\phi = 0$, $\dot\phi = 0$ (3.2), (3.25).
The plant is integrated with RK4 on the Baumgarte-stabilised hyper-matrix form (3.27)-(3.28).
'''),
("code", r'''
p = dict(model.params)
plant = model.replace(params={**p, "m_payload": 1.10 * p["m_payload"], "m_P2": 0.95 * p["m_P2"]})
dq = jnp.array([0.05, 0.0, 0.03, 0.0, 0.03, 0.0])
start = jaxctc.consistent_initial_conditions(plant, q0 + dq, crane.qd0)
print("perturbed start, max |phi| after projection:", float(start.residual[0]))

ctrl = jaxctc.LagrangeCTC(model, servo, k_alpha=20.0, k_beta=100.0)
dt = 0.01
t_end = 2.0 if SMALL else crane.t_final
ts_cl = jnp.arange(0.0, t_end + dt / 2, dt)
t0 = time.perf_counter()
roll = jaxctc.closed_loop(plant, ctrl, start.q, start.qd, ts_cl, substeps=2)
print(f"closed loop, {ts_cl.size} samples: {time.perf_counter() - t0:.1f} s (compilation included)")
se = np.abs(np.asarray(roll.servo_error))
print(f"max |sigma| at t = 0: {se[0].max():.3f}, after 1 s: {se[ts_cl >= 1.0].max():.2e}, over the last 0.5 s: {se[ts_cl >= t_end - 0.5].max():.2e}")
print("max |phi| (plant):", float(jnp.max(jnp.abs(roll.constraint_error))), "| status max:", int(roll.status.max()))
plot.plot_errors(roll, model, title="crane closed loop: LagrangeCTC, 10 % payload mismatch, perturbed start")
'''),
("md", r'''
The initial error decays with the poles of $s^2 + K_\alpha s + K_\beta$ ($K_\alpha = 20$, $K_\beta = 100$: a double
pole at $-10$), then a residual error remains: the controller computes its inputs with the wrong masses, so
(3.31) is only approximately what the plant obeys, and a PD-like law without integral action keeps a steady error of
order $\Delta m\, g / (m K_\beta)$ (notebook 4 tunes these gains). The constraint error stays at the level set by the plant's Baumgarte
stabilisation (3.27).
'''),
("code", r'''
plot.plot_trajectory(roll, model, which=("u", "servo_error"), title="closed loop: inputs and servo error")
'''),
("md", r'''
## The mechanism moving

`crane.mechanism.drawing()` describes the geometry (points with their indices in $q$, the bar, the cables, the
thruster); `plot.plot_snapshots` draws it along the closed-loop rollout (cable line widths and the thrust
arrow scale with the inputs; the grey curves are the paths of the free points), and `plot.animate` writes a GIF
(to a temporary folder: it is not part of the repository).
'''),
("code", r'''
drawing = crane.mechanism.drawing()
plot.plot_snapshots(drawing, roll, plant.params, n=6, title="crane closed loop (P1 fixed; P2 connector; P3-P4 payload)")
'''),
("code", r'''
gif = os.path.join(OUT, "crane_closed_loop.gif")
t0 = time.perf_counter()
plot.animate(drawing, roll, plant.params, gif, fps=10 if SMALL else 20, max_frames=20 if SMALL else 80)
print(f"wrote {gif} ({os.path.getsize(gif) / 1e3:.0f} kB) in {time.perf_counter() - t0:.1f} s")
'''),
("md", r'''
**Summary.** The crane has 5 degrees of freedom and 4 inputs; its task (3.16) in any of its three forms
(3.16)-(3.22) has a nonsingular coupling matrix, so acceleration-level CTC applies, and in closed loop it recovers
from a perturbed start and tolerates a 10 % mass mismatch with a small residual error. Notebook 2 shows what
happens when the coupling matrix is singular.
'''),
]

# ------------------------------------------------------------------------------------------------
NB2 = [
("md", r'''
# 2. Underactuated systems: when acceleration-level CTC fails; derivative arrays and direct discretization

The acceleration-level method of the source text stacks (3.1), (3.27) and (3.31) into one linear system for
$(\ddot q, \lambda, u)$. That works only when the inputs reach the servo-constraints at acceleration level:
the $l\times l$ coupling matrix $\sigma_q N H$ must be nonsingular. For a **collocated** task (the controlled
coordinates are actuated) it is; for a **non-collocated** one (controlled coordinates passive) it can be
exactly singular, the "tangential" case. Two methods work in both cases:

- **derivative arrays** (docs/theory.md section 4D): the time derivatives of $\sigma$, $\phi$ and (3.1) up to the
  task's relative degree, exact by Taylor-mode autodiff, solved pointwise for $q, \dot q, \lambda, u$ and their
  derivatives; no numerical differentiation, so the input error does not depend on the step;
- **direct discretization** (section 3.2.1 of the text; docs/theory.md section 4B): the discretised DAE (3.1)-(3.3)
  solved for the next state, $\lambda$ and $u$ by Newton. It differentiates the sampled task numerically, so
  below a few ms round-off wins; an accuracy monitor reports `ACCURACY_LOST` there.

This notebook: cart-pole, collocated vs non-collocated; the accuracy of all methods against the exact inputs
of a gantry crane as the step shrinks; the two feedback controllers at 0.2 ms; and why float64 is needed.
'''),
("code", COMMON),
("md", r'''
## The cart-pole: two tasks

$q = [x_{cart}\; z_{cart}\; x_{tip}\; z_{tip}]$ with a rail constraint $z_{cart} = 0$ and a rod of constant
length (3.2): $n = 4$, $m = 2$, two degrees of freedom, one input (a horizontal force $F$ on the cart):
underactuated. The rod is massless (a point mass at the tip). Two tasks (3.3), each a smooth 0.5 m move:

- `collocated`: the **cart** position follows the reference (the actuated coordinate, (3.23));
- `noncollocated`: the **tip** position follows the reference (a passive coordinate, (3.24)).
'''),
("code", r'''
cp = models.get("cartpole")
print(cp.description)
print("dims:", cp.dims, "| names:", cp.model.names["q"], cp.model.names["u"], cp.model.names["phi"])
for name, task in cp.tasks.items():
    c = jaxctc.coupling(cp.model, task, cp.q0)
    print(f"{name:14s} coupling sigma_q N H = {np.asarray(c.matrix).ravel()}  rank {int(c.rank)}  -> {c.realisation}")
    print("   ", jaxctc.task_structure(cp.model, task, cp.q0, cp.qd0, 0.0))
'''),
("md", r'''
For the tip, $\sigma_q N H = 0$: a horizontal force on the cart does not accelerate the tip *instantly*; it
first has to tilt the rod. The tip position has relative degree 4 with respect to $F$, and the hyper-matrix
of the acceleration-level method is singular. jaxctc says so instead of returning NaN silently: with
`throw=False` the status of the first step is `TANGENTIAL` (later steps, whose state is no longer defined,
report `NONFINITE`); with `throw=True` a `SolverError` points to the derivative array and direct discretization.
`jaxctc.task_structure` (above) finds the relative degrees by autodiff before anything is solved: 2 for the cart,
4 for the tip, and the dimension of the internal dynamics the task leaves free ($2(n-m) - \sum r_i$).
'''),
("code", r'''
ts = jnp.linspace(0.0, cp.t_final, 151 if SMALL else 301)
tr_bad = jaxctc.inverse_dynamics(cp.model, cp.tasks["noncollocated"], ts[:5] if SMALL else ts, cp.q0, cp.qd0,
                                 method=jaxctc.Multipliers(), throw=False)   # SMALL: the grid of the call below, one compilation
st = np.asarray(tr_bad.status)
print("status of the first steps:", [jaxctc.Status(int(s)).name for s in st[:3]])
try:
    jaxctc.inverse_dynamics(cp.model, cp.tasks["noncollocated"], ts[:5], cp.q0, cp.qd0, method=jaxctc.Multipliers())
except jaxctc.SolverError as e:
    print("\nSolverError:", str(e)[:400])
'''),
("md", r'''
## The derivative array solves both

At each time, $\sigma^{(0..r)} = 0$, $\phi^{(0..r)} = 0$ and (3.1) differentiated $0..r-2$ times, all from one Taylor-mode
autodiff pass (`jax.experimental.jet`), solved by minimum-norm Gauss-Newton for the derivatives of $q$ (to order $r$),
$\lambda$ and $u$ (to order $r-2$). The tip task is flat (internal dimension 0): the inputs follow pointwise. The
collocated task leaves the pendulum free (internal dimension 2): those directions are integrated by RK4.
For the tip task the input has to tilt the rod *before* the tip may move, so it acts earlier and is shaped
differently from the collocated one (dashed). Direct discretization (backward Euler, one Newton solve per step)
gives nearly the same input at this step; its accuracy monitor says how far to trust it.

A caveat that the status makes visible: the tip's relative degree is 4 only with the rod vertical; tilted, the
force reaches the tip at acceleration level through a weak coupling ($\propto \sin^2\theta$). At such samples the
array's null-space test cannot certify that $u$ is determined and reports `SINGULAR` rather than `SUCCESS`
(an open limitation of the current test, not a wrong input reported as good). The task is delicate for a deeper
reason too: off the vertical its internal pendulum mode oscillates at about $\sqrt{g/L}/|\theta|$, without bound as
$\theta \to 0$, so its exact inputs are not unique (docs/theory.md, section 4D). The feedback controller below
(`DerivativeArrayCTC`) holds its input over each sample and sets the input's derivatives accordingly (minimum norm),
which determines $u$ at every sample: SUCCESS throughout.
'''),
("code", r'''
trs = {}
for name, task in cp.tasks.items():
    t0 = time.perf_counter()
    trs[name] = jaxctc.inverse_dynamics(cp.model, task, ts, cp.q0, cp.qd0, method=jaxctc.DerivativeArray(), throw=False)
    be = jaxctc.inverse_dynamics(cp.model, task, ts, cp.q0, cp.qd0, method=jaxctc.Discretization(), throw=False)
    counts = {jaxctc.Status(int(c)).name: int(n) for c, n in zip(*np.unique(np.asarray(trs[name].status), return_counts=True))}
    print(f"{name:14s} derivative array status {counts}")
    print(f"{name:14s} {time.perf_counter() - t0:4.1f} s | max |F| = {float(jnp.max(jnp.abs(trs[name].u))):.3f} N | "
          f"max |sigma| = {float(jnp.max(jnp.abs(jax.vmap(task)(trs[name].q, ts)))):.1e} | "
          f"BE: max |F - F_array| = {float(jnp.max(jnp.abs(be.u - trs[name].u))):.2e} N, "
          f"ACCURACY_LOST at {int(np.sum(np.asarray(be.status) == jaxctc.Status.ACCURACY_LOST))} of {ts.shape[0]} samples")
import matplotlib.figure
fig = plot.plot_trajectory(trs["noncollocated"], cp.model, which=("q", "u"), title="cart-pole, tip task (non-collocated): derivative array")
ax = fig.axes[1]
ax.plot(np.asarray(ts), np.asarray(trs["collocated"].u[:, 0]), "--", color="0.4", label="F (collocated task)")
ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
fig
'''),
("md", r'''
### In closed loop: `DerivativeArrayCTC` and `DiscretizationCTC`

`DerivativeArrayCTC` solves, at every sample and at the *measured* state, the derivative array with
$\sigma^{(4)} = 0$ replaced by $\sigma^{(4)} + K_3\sigma^{(3)} + \dots + K_0\sigma = 0$ (four poles at $-$`bandwidth`), the
generalisation of (3.31) to relative degree 4 (docs/theory.md section 4D). `DiscretizationCTC` predicts one sample
from the measured state with the motion the zero-order-hold plant makes (constant acceleration over the sample),
with the servo-constraint replaced by the PD law $\ddot e + K_D\dot e + K_P e = 0$ on the servo error, discretised
with the same held motion (section 4B). Plant: tip mass 10 % heavier than the
controller's model.
'''),
("code", r'''
dt = 0.01
plant = cp.model.replace(params={**cp.model.params, "m_tip": 1.1 * cp.model.params["m_tip"]})
ts_cl = jnp.arange(0.0, cp.t_final + dt / 2, dt)
ctrls = {"DerivativeArrayCTC": jaxctc.DerivativeArrayCTC(cp.model, cp.tasks["noncollocated"], bandwidth=10.0),
         "DiscretizationCTC": jaxctc.DiscretizationCTC(cp.model, cp.tasks["noncollocated"], kp=100.0, kd=20.0)}
rolls = {}
for name, ctrl in ctrls.items():
    t0 = time.perf_counter()
    rolls[name] = roll = jaxctc.closed_loop(plant, ctrl, cp.q0, cp.qd0, ts_cl, substeps=2, throw=False)
    print(f"{name:18s} {time.perf_counter() - t0:.1f} s | max |tip error| = {float(jnp.max(jnp.abs(roll.servo_error))):.2e} m | "
          f"statuses {dict(zip(*[list(map(lambda c: jaxctc.Status(int(c)).name, u)) if i == 0 else u.tolist() for i, u in enumerate(np.unique(np.asarray(roll.status), return_counts=True))]))}")
plot.plot_errors(rolls["DerivativeArrayCTC"], cp.model, title="cart-pole tip task, DerivativeArrayCTC, 10 % tip-mass mismatch")
'''),
("code", r'''
plot.plot_snapshots(cp.mechanism.drawing(), roll, plant.params, n=5, title="cart-pole: the tip follows 0 -> 0.5 m")
'''),
("md", r'''
## Accuracy against the step size: the gantry crane

The trolley crane (trolley on a rail driven by $F$, load on a hoisted cable with tension $T$; the load position
is the task) is differentially flat, so its exact inputs are known in closed form
(`jaxctc.models.trolley_crane.exact_inputs`). Its task is non-collocated (the force $F$ reaches the load through
four derivatives), the hard case. Three methods, each against the exact inputs, from 16 ms to 0.25 ms:

- the derivative array: exact derivatives, no lag: the error is round-off level at every step;
- direct discretization by backward Euler (inputs reported at the time they act: BE lags a quantity that reaches
  $\sigma$ through $r$ derivatives by $r/2$ samples): first order in $h$;
- direct discretization by BDF2: second order in $h$ away from the reference's kinks (its 5th derivative jumps at
  the start and end of the move).

Both discretizations impose $\sigma = 0$ on *sampled* values, which differentiates the task numerically four times:
round-off in $\sigma$ is amplified about $2^r/h^r$, so below about 1 ms the error grows again. The accuracy monitor
estimates the input error (truncation from the differences of $u$, round-off from its high-frequency content) and
reports `ACCURACY_LOST` wherever it exceeds 1 % of the input's peak: the last column.
'''),
("code", r'''
from jaxctc.models.trolley_crane import exact_inputs
tc = models.get("trolley_crane", T=1.0, t_final=1.2) if SMALL else models.get("trolley_crane", T=2.0, t_final=2.4)
print(tc.description)
print(jaxctc.task_structure(tc.model, tc.servo, tc.q0, tc.qd0, 0.0))
exact = jax.jit(jax.vmap(exact_inputs, in_axes=(0, None, None)))
steps = [0.016] if SMALL else [0.016, 0.008, 0.004, 0.002, 0.001, 0.0005, 0.00025]   # SMALL (tests): one step; each grid costs a compilation per method
methods = {"derivative array": jaxctc.DerivativeArray(order=4, integrate=False),
           "BE": jaxctc.Discretization(scheme="be"), "BDF2": jaxctc.Discretization(scheme="bdf2")}
errs = {name: [] for name in methods}
print(f"{'h [ms]':>7} " + " ".join(f"{name + ' err':>20} {'lost':>5}" for name in methods))
for h in steps:
    ts_h = jnp.asarray(np.arange(0, int(round(tc.t_final / h)) + 1) * h)
    ue = np.asarray(exact(ts_h, tc.model.params, tc.servo.params))
    row = f"{h * 1e3:7.2f} "
    for name, m in methods.items():
        tr = jaxctc.inverse_dynamics(tc.model, tc.servo, ts_h, tc.q0, tc.qd0, method=m, throw=False)
        e = float(np.max(np.abs(np.asarray(tr.u) - ue) / np.abs(ue).max(axis=0)))
        errs[name].append(e)
        row += f"{e:20.2e} {np.mean(np.asarray(tr.status) == jaxctc.Status.ACCURACY_LOST):5.0%}"
    print(row)
'''),
("code", r'''
fig = plot.figure((6.0, 3.8))
ax = fig.subplots()
H_ = np.asarray(steps)
for name, mk in zip(methods, ("o-", "s-", "^-")):
    ax.loglog(H_, np.maximum(errs[name], 1e-16), mk, label=name)
ax.loglog(H_, errs["BE"][0] * H_ / H_[0], "k:", lw=0.8, label="slope 1")
ax.axhline(0.01, color="tab:red", lw=0.8, ls="--", label="rtol = 1 % (monitor)")
ax.set_xlabel("step h [s]"); ax.set_ylabel("max |u - u_exact| / peak"); ax.grid(True, which="both", alpha=0.3)
ax.legend(fontsize=8); ax.set_title("trolley crane: input error against the step", fontsize=10)
fig
'''),
("md", r'''
## Feedback at 0.2 ms: `DerivativeArrayCTC` against `DiscretizationCTC`

The same trolley task in closed loop with an exact model and an exact start, sampled at 0.2 ms.
`DerivativeArrayCTC` imposes the fourth-order error dynamics $e^{(4)} + K_3 e^{(3)} + \dots + K_0 e = 0$ (four poles
at $-20$ rad/s) exactly, so with an exact model it stays on the exact input (the remaining error is the zero-order
hold's). `DiscretizationCTC` imposes one held-input step of the second-order PD law on the servo error; on a
relative-degree-4 task it differentiates the sampled task numerically, so at small steps round-off in its input
grows (about $2^r/h^r$) and its monitor flags the samples where that noise exceeds `rtol` (the count printed
below); the servo error printed beside it shows how far the load is from the task.
'''),
("code", r'''
dt = 2e-4
ts_fb = jnp.asarray(np.arange(0, int(round((0.05 if SMALL else 1.0) / dt)) + 1) * dt)
ue = np.asarray(exact(ts_fb, tc.model.params, tc.servo.params))
fb = {"DerivativeArrayCTC": jaxctc.DerivativeArrayCTC(tc.model, tc.servo),
      "DiscretizationCTC": jaxctc.DiscretizationCTC(tc.model, tc.servo)}
fig = plot.figure((7.0, 3.6)); ax = fig.subplots()
for name, ctrl in fb.items():
    r = jaxctc.closed_loop(tc.model, ctrl, tc.q0, tc.qd0, ts_fb, throw=False)
    e = np.abs(np.asarray(r.u)[:, 0] - ue[:, 0]) / np.abs(ue[:, 0]).max()
    print(f"{name:18s} max |F - F_exact| / peak = {e.max():.2e} | max |load error| = "
          f"{float(jnp.max(jnp.abs(r.servo_error))):.1e} m | ACCURACY_LOST at "
          f"{int(np.sum(np.asarray(r.status) == jaxctc.Status.ACCURACY_LOST))} samples")
    ax.plot(np.asarray(ts_fb), np.asarray(r.u)[:, 0], lw=0.8, label=name)
ax.plot(np.asarray(ts_fb), ue[:, 0], "k--", lw=1, label="F exact")
ax.set_ylim(1.5 * ue[:, 0].min() - 1, 1.5 * ue[:, 0].max() + 1)
ax.set_xlabel("time t [s]"); ax.set_ylabel("F [N]"); ax.legend(fontsize=8); ax.grid(True, alpha=0.3)
ax.set_title("trolley crane in closed loop, 0.2 ms sampling", fontsize=10)
fig
'''),
("md", r'''
## Why float64: the conditioning of the Newton matrix

The Newton matrix of one backward-Euler step is the Jacobian of the residual
$[\,M(\dot q_{k+1} - \dot q_k) + h(C + \phi_q^T\lambda - H u);\ \phi(q_{k+1});\ \sigma(q_{k+1}, t_{k+1})\,]$
with $q_{k+1} = q_k + h\dot q_{k+1}$, in the unknowns $(\dot q_{k+1}, \lambda, u)$. The force $F$ enters $\sigma$ only through
four integrations, so the matrix degenerates like a power of $h$. We build it here in a few lines and print its
condition number: already at a few milliseconds it exceeds $1/\varepsilon_{32} \approx 10^7$, so in single
precision the computed input is meaningless.
'''),
("code", r'''
n, m, l = 4, 1, 2
model_tc, servo_tc = tc.model, tc.servo
lam0, u0 = jnp.zeros(m), exact_inputs(0.0, model_tc.params, servo_tc.params)

@jax.jit
def newton_matrix(h, q=tc.q0, v=tc.qd0, t=0.0):
    def F(z):
        v1, lam, u = z[:n], z[n:n + m], z[n + m:]
        q1 = q + h * v1
        A = jax.jacfwd(model_tc.phi)(q1, t + h)
        dyn = model_tc.M(q1) @ (v1 - v) + h * (model_tc.C(q1, v1, t + h) + A.T @ lam - model_tc.H(q1) @ u)
        return jnp.concatenate([dyn, model_tc.phi(q1, t + h), servo_tc(q1, t + h)])
    return jax.jacfwd(F)(jnp.concatenate([v, lam0, u0]))

print(f"{'h [s]':>8} {'cond(J)':>10}")
for h in (0.05, 0.02, 0.01, 0.005, 0.002, 0.001):
    print(f"{h:8.3f} {np.linalg.cond(np.asarray(newton_matrix(jnp.asarray(h)))):10.2e}")
print("1/eps float32 = %.1e, 1/eps float64 = %.1e" % (1 / np.finfo(np.float32).eps, 1 / np.finfo(np.float64).eps))
'''),
("md", r'''
(jaxctc scales rows and unknowns before it factors, which helps by some orders of magnitude but does not remove the
power of $h$.) To see it, run the same inverse dynamics with JAX's float32 default: in a fresh process with
`JAXCTC_DISABLE_X64=1` (x64 can only be chosen before JAX computes anything). The grid step is a power of two,
so that the float32 time grid is exactly uniform.
'''),
("code", r'''
import subprocess, sys, json, textwrap
h32 = 2.0 ** -7          # 7.8 ms, exact in float32
t32 = 1.0 if SMALL else 4.0
script = textwrap.dedent(f"""
    import json, warnings, numpy as np, jax, jax.numpy as jnp, jaxctc
    from jaxctc import models
    tc = models.get("trolley_crane")
    ts = jnp.asarray(np.arange(0, {int(t32 / h32)} + 1) * {h32}, jnp.float32)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        tr = jaxctc.inverse_dynamics(tc.model, tc.servo, ts, tc.q0, tc.qd0, method=jaxctc.Discretization(), throw=False)
    print(json.dumps(dict(x64=bool(jax.config.jax_enable_x64), dtype=str(tr.u.dtype), u=np.asarray(tr.u, np.float64).tolist(),
                          status=np.asarray(tr.status).tolist(), warnings=[str(x.message) for x in w])))
""")
res = subprocess.run([sys.executable, "-c", script], env={**os.environ, "JAXCTC_DISABLE_X64": "1"},
                     capture_output=True, text=True, check=True)
r32 = json.loads(res.stdout.strip().splitlines()[-1])
print("float32 run: x64 =", r32["x64"], "| dtype", r32["dtype"], "| warnings:", r32["warnings"])
ts32 = np.arange(0, int(t32 / h32) + 1) * h32
u32 = np.asarray(r32["u"])
tc6 = models.get("trolley_crane")  # the default 6 s move, as in the float32 process
tr64 = jaxctc.inverse_dynamics(tc6.model, tc6.servo, jnp.asarray(ts32), tc6.q0, tc6.qd0, method=jaxctc.Discretization(), throw=False)
ue = np.asarray(exact(jnp.asarray(ts32), tc6.model.params, tc6.servo.params))
print(f"max |F - F_exact|: float64 {np.abs(np.asarray(tr64.u)[:, 0] - ue[:, 0]).max():.3e} N, "
      f"float32 {np.abs(u32[:, 0] - ue[:, 0]).max():.3e} N")
fig = plot.figure((7.0, 3.5)); ax = fig.subplots()
ax.plot(ts32, u32[:, 0], lw=0.8, color="tab:red", label="F, float32")
ax.plot(ts32, np.asarray(tr64.u)[:, 0], lw=1.5, label="F, float64")
ax.plot(ts32, ue[:, 0], "k--", lw=1, label="F exact")
ax.set_ylim(-5 * np.abs(ue[:, 0]).max(), 5 * np.abs(ue[:, 0]).max())
ax.set_xlabel("time t [s]"); ax.set_ylabel("F [N]"); ax.legend(fontsize=8); ax.grid(True, alpha=0.3)
ax.set_title(f"trolley crane, h = {h32 * 1e3:.1f} ms: float32 gives a wrong input", fontsize=10)
fig
'''),
("md", r'''
**Summary.** A non-collocated output of relative degree 4 makes the coupling matrix $\sigma_q N H$ singular:
acceleration-level CTC reports `TANGENTIAL`. The derivative array realises it exactly at any step, open loop
(`method=jaxctc.DerivativeArray()`) and in closed loop (`DerivativeArrayCTC`). Direct discretization realises it too,
with an input error that falls like $h$ (BE) or $h^2$ (BDF2) down to about a millisecond; below that, and at any
step in float32, round-off dominates, and its accuracy monitor reports `ACCURACY_LOST` instead of `SUCCESS`.
Keep float64 (jaxctc's default).
'''),
]

# ------------------------------------------------------------------------------------------------
NB3 = [
("md", r'''
# 3. Many crane tasks at once: which tasks miss the tolerance, and which gains meet it?

One closed loop tells little about a controller. `jaxctc.TaskSet.sample` draws many tasks around the crane's
default one (reference targets, plant masses and inertias), and `jaxctc.evaluate` runs all their closed loops
as one `jax.vmap`-ed, `jax.jit`-ed computation (in chunks, sharded over the devices), keeping per-task metrics,
a per-task status, and the full trajectories of a few tasks. Everything here is the crane of Fig. 3.1 with the
task (3.16) and `LagrangeCTC` (3.31).

The plan: run a first gain pair on 512 tasks, find that most tasks miss a 1 cm tolerance, explain the error
from the model mismatch with a formula that predicts each task's error, choose the gains from that formula,
and check which tasks still fail and why. (Numbers quoted in the text are those of the full-size run, 512 tasks;
the tests run a 24-task version.)
'''),
("code", COMMON),
("md", r'''
## Sample the tasks

Targets of the rest-to-rest reference $(x_C, z_C, h_{cc}, \alpha)$ uniformly in a ball of radius 0.4 (metres and
radians) around the default target; the plant's payload mass, connector mass and payload inertia each scaled by
an independent factor in $[0.7, 1.3]$ (the controller keeps the nominal model: mismatch). Every task starts on
its reference ($\phi = 0$, $\sigma = 0$); unreachable targets are redrawn.
'''),
("code", r'''
crane = models.get("crane")
B = 24 if SMALL else 512
t0 = time.perf_counter()
tasks = jaxctc.TaskSet.sample(crane, B, seed=0, target_radius=0.4, param_spread=0.3)
print(f"{len(tasks)} tasks sampled in {time.perf_counter() - t0:.1f} s;", tasks.info)
target = np.asarray(tasks.servo_params["target"])
nominal = crane.model.params
mass_ratio = np.asarray(tasks.plant_params["m_payload"]) / float(nominal["m_payload"])
connector_ratio = np.asarray(tasks.plant_params["m_P2"]) / float(nominal["m_P2"])
d_p, d_c = mass_ratio - 1.0, connector_ratio - 1.0   # relative mass mismatch of payload and connector
'''),
("md", r'''
## Evaluate them in closed loop: the first gains

Sample time 20 ms, one RK4 substep, servo gains $K_\alpha = 20$, $K_\beta = 100$ (3.31). The coarse step is deliberate:
it makes the differences between tasks visible.
'''),
("code", r'''
dt = 0.02
ts = jnp.arange(0.0, (2.0 if SMALL else crane.t_final) + dt / 2, dt)
def ctc(k_alpha, k_beta):
    return jaxctc.LagrangeCTC(crane.model, crane.servo, k_alpha=float(k_alpha), k_beta=float(k_beta))
t0 = time.perf_counter()
result = jaxctc.evaluate(crane.model, ctc(20.0, 100.0), tasks, ts, keep=[0, 1], progress=False, metadata={"notebook": "03"})
print(f"evaluated {len(result)} closed loops of {ts.size} samples in {time.perf_counter() - t0:.1f} s (compilation included)\n")
print(result.summary())
'''),
("md", r'''
## Status and error distribution

Every task has its own status (`jaxctc.Status`): a failing task (singular matrix, Newton not converged,
non-finite state) never changes the results of the others.
'''),
("code", r'''
print(result.status_counts())
plot.plot_status_counts(result)
'''),
("code", r'''
plot.plot_error_distribution(result)
'''),
("md", r'''
## Error against task parameters

Which tasks are hard? The RMS servo error against the payload-mass mismatch (the controller computes its inputs
with the nominal masses) and, as a heat map, against the payload and connector mass ratios together; then against
the target's position.
'''),
("code", r'''
plot.plot_error_vs_parameter(result, mass_ratio, "plant payload mass / model payload mass",
                             values2=connector_ratio, name2="plant connector mass / model connector mass", bins=4 if SMALL else 10)
'''),
("code", r'''
plot.plot_error_vs_parameter(result, target[:, 0], "target x_C [m]", metric="servo_max",
                             values2=target[:, 1], name2="target z_C [m]", bins=4 if SMALL else 10)
'''),
("md", r'''
All statuses are `SUCCESS`: a controller "fails" here in the sense of a missed tolerance, not of a solver
failure. The error grows with the payload-mass mismatch (left), is largest in the corners of the heat map where
payload and connector masses are off in opposite directions (right), and hardly depends on the target (the second
figure).

## Why: the steady error of a law without integral action

Take a task at rest on its target, $\dot\sigma = 0$. The controller solves its *model* for the inputs $u$ that
give $\ddot\sigma = -K_\beta\sigma$ (3.31); the plant, with the same $u$ and its own masses, is at rest. Subtract the
two equations of motion (3.1): the inputs (cable tensions, fan) cancel, and what remains is that the model
accelerates, under the difference of the weights, as a free body would: the payload by $\delta_p g$ and the
connector by $\delta_c g$ upwards, $\delta = m_{plant}/m_{model} - 1$ (a heavier plant needs more lift than the model
thinks; the bar-length constraint (3.14) is not loaded by a uniform vertical acceleration, and the inertia does not
enter at rest). With $z_C$ the payload centre and $h_{cc} = z_2 - z_C$:

$$\sigma_\infty = \frac{g}{K_\beta}\,\bigl(0,\; -\delta_p,\; \delta_p - \delta_c,\; 0\bigr),\qquad
|\sigma_\infty| = \frac{g}{K_\beta}\sqrt{\delta_p^2 + (\delta_p - \delta_c)^2}.$$

So the error is the familiar $\Delta m\, g / (m K_\beta)$ in $z_C$, *plus* a connector-height error that is largest
when payload and connector masses are off in opposite directions: at the corner $\delta_p = -\delta_c = \pm 0.3$ of the
sampled box it is $\sqrt{0.3^2 + 0.6^2} = 0.67$ times $g/K_\beta$, twice the payload term alone. It does not depend on the
target. Check it against the run (the kept tasks' final error vector, and the final error of every task):
'''),
("code", r'''
g = float(nominal["g"])
def predicted(k_beta):
    """(B,) predicted steady |sigma| and (B, 4) its components, from the masses of each task."""
    vec = g / k_beta * np.stack([0 * d_p, -d_p, d_p - d_c, 0 * d_p], axis=1)
    return np.linalg.norm(vec, axis=1), vec
tol = 0.01
pred, vec = predicted(100.0)
for i in (0, 1):
    print(f"task {i}: final sigma {np.asarray(result.trajectory(i).servo_error)[-1]} m\n        predicted    {vec[i]} m")
ratio = np.asarray(result["servo_final"]) / pred
print(f"all tasks: final |sigma| / predicted in [{ratio.min():.4f}, {ratio.max():.4f}]")
ratio = np.asarray(result["servo_max"]) / pred
print(f"max over time |sigma| / predicted: median {np.median(ratio):.3f}, 99th percentile {np.percentile(ratio, 99):.3f}")
dist = np.linalg.norm(target - np.asarray(crane.servo.params["target"]), axis=1)
print(f"correlation of servo_max with the prediction: {np.corrcoef(pred, result['servo_max'])[0, 1]:.4f}, "
      f"with the target's distance from the default target: {np.corrcoef(dist, result['servo_max'])[0, 1]:.2f}")
bad = np.asarray(result["servo_max"]) > tol
print(f"{bad.sum()} of {len(result)} tasks exceed |sigma| = {tol * 100:.0f} cm at some time; "
      f"predicted steady |sigma| > {tol * 100:.0f} cm for {(pred > tol).sum()}")
'''),
("md", r'''
At the end of the run the prediction holds to 0.04 % for every task. The maximum over time is a little larger
(median +2 %, 99th percentile +12 %): the transient of the move and of the mismatch's onset at $t = 0$ adds to the
steady part; the largest ratios belong to tasks whose mismatch is almost zero, where the transient is all there is.
With $K_\beta = 100$ the worst sampled task is predicted at $0.666\, g/K_\beta = 6.5$ cm and measures 6.7 cm (the table
below): 473 of the 512 tasks miss 1 cm, all but one of them predicted to.

## Choosing the gains

The error falls like $1/K_\beta$; $K_\alpha = 2\sqrt{K_\beta}$ keeps the continuous error dynamics
$\ddot\sigma + K_\alpha\dot\sigma + K_\beta\sigma = 0$ critically damped. Two designs for a 1 cm tolerance:

- **B, the payload rule** $\Delta m\, g/(m K_\beta)$, the usual estimate: the worst payload mismatch 0.3 needs
  $K_\beta \ge 0.3\, g / 1\,\mathrm{cm} = 294$; with some margin $K_\beta = 400$, $K_\alpha = 40$.
- **C, the complete estimate** above: $K_\beta \ge 0.67\, g / 1\,\mathrm{cm} = 658$; $K_\beta = 700$, $K_\alpha = 52.9$.

Can the 20 ms sample time carry these gains? For the double integrator sampled with zero-order hold (the CTC
loop of each servo-constraint with an exact model; docs/theory.md section 8, notebook 5) the multipliers depend on
$a = K_\alpha\Delta t$, $b = K_\beta \Delta t^2$ only; with $a = 2\sqrt b$ they are real for every $b$, the loop is
stable iff $\sqrt b < 1$ ($K_\beta < 1/\Delta t^2 = 2500$), and both multipliers are non-negative (no sample-to-sample
ringing) iff $\sqrt b \le 2 - \sqrt 2$, their product $1 - 2\sqrt b + b/2$ being zero there: $K_\beta \le 858$ at 20 ms.
Both designs are inside, so the sample time can stay. `jaxctc.sampled_stability` checks the crane itself (exact
model, at rest at the start): its servo multipliers next to the double integrator's, and the spectral radius,
which is set by the undamped internal swing of the payload (multipliers at $|z| \approx 1$, notebook 5).
'''),
("code", r'''
designs = {"A: first (K_beta = 100)": (20.0, 100.0),
           "B: payload rule (K_beta = 400)": (2 * np.sqrt(400.0), 400.0),
           "C: complete estimate (K_beta = 700)": (2 * np.sqrt(700.0), 700.0)}
print(f"K_beta needed for 1 cm: payload rule {0.3 * g / tol:.0f}, complete estimate {np.hypot(0.3, 0.6) * g / tol:.0f}")
for name, (ka, kb) in designs.items():
    a, b = ka * dt, kb * dt**2
    di = np.sort(np.roots([1.0, -(2 - a - b / 2), 1 - a + b / 2]).real)[::-1]
    s = jaxctc.sampled_stability(crane.model, ctc(ka, kb), crane.q0, crane.qd0, 0.0, dt)
    real = np.sort(s.multipliers[np.abs(s.multipliers.imag) < 1e-9].real)[::-1]
    print(f"{name:36s} K_alpha = {ka:5.1f}: a = {a:.3f}, b = {b:.3f} | double integrator {np.round(di, 3)} | "
          f"crane: servo multipliers {np.round(real[[0, -1]], 3)}, spectral radius {s.spectral_radius:.6f} "
          f"({'stable' if s.stable else 'UNSTABLE'})")
'''),
("md", r'''
The crane's servo multipliers are the double integrator's to within 0.01. The first gains are, strictly,
*unstable* at 20 ms: the internal swing's multiplier sits just outside the unit circle (1.000064 per sample, an
amplitude growth of $1.000064^{200} - 1 = 1.3$ % over the 4 s run; harmless here, not over minutes), while both new
designs pull it just inside.

Evaluate both designs on the same tasks. The gains are array leaves of the controller, so the compiled batch of the
first run is reused (the times below are the runs alone).
'''),
("code", r'''
results = {"A: first (K_beta = 100)": result}
for name, (ka, kb) in list(designs.items())[1:]:
    t0 = time.perf_counter()
    results[name] = jaxctc.evaluate(crane.model, ctc(ka, kb), tasks, ts, keep=[0, 1], progress=False, metadata={"notebook": "03"})
    print(f"{name}: {len(tasks)} closed loops in {time.perf_counter() - t0:.2f} s")
print(f"\n{'gains':36s} {'statuses':>16s} {'meet 1 cm':>12s} {'max |sigma| [mm]':>17s} {'predicted > 1 cm':>17s}")
for name, r in results.items():
    sm = np.asarray(r["servo_max"])
    print(f"{name:36s} {str(r.status_counts()):>16s} {np.sum(sm <= tol):5d} ({np.mean(sm <= tol):4.0%}) "
          f"{sm.max() * 1e3:17.2f} {np.sum(predicted(designs[name][1])[0] > tol):17d}")
'''),
("md", r'''
## The failures, task by task

The left panel puts every task's measured maximum error against its predicted steady error, for the three gain
sets: the points lie on (just above) the line, so the formula explains which tasks fail. The right panel shows
design B's tasks in the plane of the two mass mismatches: the payload rule only guards against $|\delta_p|$ (its
limit, $|\delta_p| = 0.41$ for $K_\beta = 400$, lies outside the box), the failures lie beyond the ellipse
$\sqrt{\delta_p^2 + (\delta_p - \delta_c)^2} = K_\beta\cdot 1\,\mathrm{cm}/g = 0.41$ of the complete estimate, i.e. in
the corners where payload and connector are off in *opposite* directions (a heavy payload under a light
connector or the reverse): the connector-height error $|\delta_p - \delta_c|\, g/K_\beta$ is what they miss.
'''),
("code", r'''
kb_B = designs["B: payload rule (K_beta = 400)"][1]
rB = results["B: payload rule (K_beta = 400)"]
smB = np.asarray(rB["servo_max"]); failB = smB > tol
predB = predicted(kb_B)[0]
fig = plot.figure((11.0, 4.3)); ax, ax2 = fig.subplots(1, 2)
for (name, r), mk in zip(results.items(), ("o", "s", "^")):
    ax.loglog(predicted(designs[name][1])[0], np.asarray(r["servo_max"]), mk, ms=3, alpha=0.5, label=name)
lim = np.array([1e-5, 0.1])
ax.loglog(lim, lim, "k-", lw=0.8, label="prediction")
ax.axhline(tol, color="tab:red", ls="--", lw=0.8, label="tolerance 1 cm"); ax.axvline(tol, color="tab:red", ls=":", lw=0.8)
ax.set_xlabel("predicted steady |sigma| = g/K_beta sqrt(d_p^2 + (d_p - d_c)^2) [m]"); ax.set_ylabel("measured max |sigma| [m]")
ax.set_xlim(1e-5, 0.1); ax.set_ylim(1e-5, 0.1); ax.grid(True, which="both", alpha=0.3); ax.legend(fontsize=7)
ax2.scatter(d_p[~failB], d_c[~failB], s=10, alpha=0.6, label=f"meets 1 cm ({(~failB).sum()})")
ax2.scatter(d_p[failB], d_c[failB], s=18, marker="x", color="tab:red", label=f"misses 1 cm ({failB.sum()})")
th = np.linspace(0, 2 * np.pi, 400); rr = kb_B * tol / g
x_e, y_e = rr * np.cos(th), rr * np.sin(th)          # d_p = x, d_p - d_c = y on the circle of radius rr
ax2.plot(x_e, x_e - y_e, "k-", lw=0.8, label="predicted |sigma| = 1 cm")
ax2.set_xlim(-0.32, 0.32); ax2.set_ylim(-0.32, 0.32); ax2.set_aspect("equal")
ax2.set_xlabel("payload mismatch d_p = m_plant/m_model - 1"); ax2.set_ylabel("connector mismatch d_c")
ax2.legend(fontsize=7, loc="upper right"); ax2.grid(True, alpha=0.3)
ax2.set_title("design B: which tasks miss 1 cm", fontsize=10)
fig.tight_layout()
opposite = np.sign(d_p) != np.sign(d_c)
print(f"design B: {failB.sum()} of {len(rB)} tasks miss 1 cm; {np.sum(failB & (predB > tol))} of them are predicted to "
      f"(steady error > 1 cm); the rest, {np.sum(failB & (predB <= tol))}, are predicted within "
      f"{(tol - predB[failB & (predB <= tol)]).max() * 1e3 if np.any(failB & (predB <= tol)) else 0:.2f} mm of it and pushed over by the transient")
print(f"          {np.sum(failB & opposite)} of the {failB.sum()} have payload and connector mismatches of opposite sign; "
      f"|d_p - d_c| of the failing tasks >= {np.abs(d_p - d_c)[failB].min() if failB.any() else np.nan:.2f} "
      f"(all tasks: up to {np.abs(d_p - d_c).max():.2f}); predicted tasks the run passes: {np.sum(~failB & (predB > tol))}")
order = np.argsort(-smB)[:5]
print("\nworst five under design B:   task   d_p     d_c    predicted [mm]  measured [mm]")
for i in order:
    print(f"{'':28s}{i:5d} {d_p[i]:+.3f}  {d_c[i]:+.3f}  {predB[i] * 1e3:12.2f}  {smB[i] * 1e3:13.2f}")
smC = np.asarray(results["C: complete estimate (K_beta = 700)"]["servo_max"]); w = int(np.argmax(smC))
print(f"design C's worst task: {w} (d_p {d_p[w]:+.3f}, d_c {d_c[w]:+.3f}): predicted "
      f"{predicted(designs['C: complete estimate (K_beta = 700)'][1])[0][w] * 1e3:.2f} mm, measured {smC[w] * 1e3:.2f} mm")
fig
'''),
("md", r'''
So the remaining failures of design B are understood: 79 of its 85 failing tasks are predicted by the complete
estimate, the other 6 are predicted within 0.37 mm of the tolerance and pushed over by the transient (a few per
cent, above), and 83 of the 85 have payload and connector mass errors of opposite sign. Design C, chosen from the
complete estimate, meets 1 cm on all 512 tasks at the same 20 ms; its worst task (task 105, printed
above) is predicted at 9.1 mm and measures 9.6 mm. Beyond this, higher $K_\beta$ buys less error only until the sample time ($K_\beta \lesssim 860$ for
non-negative multipliers at 20 ms, $< 2500$ for stability), measurement noise and input rates (not modelled here)
stop it; a law with integral action removes the steady error altogether.

## Save, reload, look at a kept trajectory

`BatchResult.save` writes one `.npz` (metrics, the kept trajectories and JSON metadata: versions, controller
gains, grid, seed, ...) atomically; `jaxctc.load` reads it back. Here: design C.
'''),
("code", r'''
final = results["C: complete estimate (K_beta = 700)"]
path = final.save(os.path.join(OUT, "crane_batch.npz"))
back = jaxctc.load(path)
print(path, f"{os.path.getsize(path) / 1e3:.0f} kB")
print("same metrics:", all(np.array_equal(back[k], final[k]) for k in final.metrics))
print("meta:", {k: back.meta[k] for k in ("model", "tasks", "controller", "seed", "notebook")})
plot.plot_errors(back.trajectory(0), crane.model, title="task 0, design C (reloaded)")
'''),
]

# ------------------------------------------------------------------------------------------------
NB4 = [
("md", r'''
# 4. Tuning Baumgarte and servo gains by gradient descent

The text leaves the choice of the Baumgarte parameters $\alpha, \beta$ of (3.27) to rules of thumb, and the servo
gains $K_\alpha, K_\beta$ of (3.31) to the designer. Since a jaxctc closed loop is one differentiable
`lax.scan`, a loss of the rollout has a gradient with respect to every gain, and `jaxctc.tune` runs optax on
the batch-mean loss over a set of training tasks, watching a held-out validation set. Gains stay positive by a
log parametrisation.

Two tuning problems ship with the example models (`jaxctc.models`):
1. `baumgarte_problem()`: the plant integrator's $\alpha, \beta$ (3.27) at a coarse step (20 ms, one RK4 step),
   minimising the drift of the bar-length constraint (3.14);
2. `crane_servo_problem()`: `LagrangeCTC`'s $K_\alpha, K_\beta$ (3.31) under a ±20 % mass mismatch, a push and a
   random disturbance, minimising tracking error plus a small input-rate penalty.

The second improves its validation loss by more than an order of magnitude, the first by about a third. After each
run the notebook explains the factor: what the loss measures, what the gains can and cannot change, checked by
evaluating the loss away from the tuned point. (Numbers quoted in the text are those of the full-size run; the
tests run a smaller one: fewer tasks and steps, a 0.5 s horizon, coarser grids.)
'''),
("code", COMMON),
("code", r'''
import dataclasses
from jaxctc.models import baumgarte_problem, crane_servo_problem
size = dict(n_train=2, n_val=2, t_final=0.5) if SMALL else {}
steps_b, steps_s = (6, 10) if SMALL else (30, 30)   # SMALL: one compile each all the same; more Baumgarte steps overshoot on 2 tasks
'''),
("md", r'''
## 1. Baumgarte gains of the plant integrator (3.27)

The plant integrates the index-1 form (3.28), in which the bar-length constraint obeys
$\ddot\phi + 2\alpha\dot\phi + \beta^2\phi = 0$ (default $\alpha = \beta = 10$). The exact solution keeps $\phi = 0$; the
numerical one drifts. The loss is $10^{12}$ times the time mean of $\phi^2$ over tasks that start with random
consistent velocities (the bar swings and turns); $\phi = |P_3P_4|^2 - L^2 \approx 2L\,\Delta L$, so a loss of 0.46 is an RMS
length error of $\sqrt{0.46\cdot 10^{-12}}/(2L) = 0.56\ \mu$m for $L = 0.6$ m.
'''),
("code", r'''
prob_b = baumgarte_problem(**size)
print(prob_b.description, "| train tasks:", len(prob_b.train_tasks), "| samples:", prob_b.ts.size)
res_b = prob_b.run(steps=steps_b)
print(f"tuned in {res_b.wall_time:.1f} s: {res_b.initial_gains} -> { {k: float(v) for k, v in res_b.gains.items()} }")
print(f"validation loss {res_b.val_initial:.3e} -> {res_b.val_final:.3e} (x{res_b.val_factor:.2f} lower)")
L34 = float(prob_b.plant.model.params["L_payload"])
print(f"RMS bar-length error {np.sqrt(res_b.val_initial * 1e-12) / (2 * L34) * 1e6:.2f} -> "
      f"{np.sqrt(res_b.val_final * 1e-12) / (2 * L34) * 1e6:.2f} micrometres")
plot.plot_tuning(res_b, title="Baumgarte alpha, beta: constraint-drift loss")
'''),
("md", r'''
### Why only a modest factor: the step, not the gains, sets the drift

Each RK4 step leaves a local truncation error in $(q, \dot q)$, largest for the fastest motions of the loop (the
payload's swing at about 11 rad/s, the servo and Baumgarte modes at about 10 s$^{-1}$: $\omega h \approx 0.2$ at 20 ms),
and part of it lands in $(\phi, \dot\phi)$. The Baumgarte terms
do not prevent that error; they only make it decay (time constant $1/\alpha = 0.1$ s, five steps, at the default)
instead of accumulating. Faster decay helps only until the stabilisation itself is no longer resolved by the step:
for $\beta \ll \alpha$ the fast root of $s^2 + 2\alpha s + \beta^2$ is $\approx -2\alpha$, and RK4 is stable on the negative real
axis only for $|s h| < 2.785$, i.e. $\alpha < 2.785/(2h) \approx 70\ \mathrm{s}^{-1}$ at $h = 20$ ms. So the best gains can
remove the accumulation, never the one-step error, and the attainable factor is small. Two checks, both with the
public `closed_loop` and the problem's own loss on the validation tasks, each one `jax.jit`-ed, `jax.vmap`-ed call:
the loss over a grid of $(\alpha, \beta)$ (is there a much better point that the descent missed?), and the loss with the
plant's RK4 step halved and quartered (`substeps` = 2, 4; the controller still samples at 20 ms).
'''),
("code", r'''
val_b = prob_b.val_tasks
def drift_losses(substeps):
    """jitted (G,) alpha, (G,) beta -> (G,) validation-mean loss of the Baumgarte problem."""
    @jax.jit
    def losses(alpha, beta):
        def one(a, b, q0, qd0):
            r = jaxctc.closed_loop(dataclasses.replace(prob_b.plant, alpha=a, beta=b), prob_b.controller, q0, qd0,
                                   prob_b.ts, substeps=substeps, throw=False)
            return prob_b.loss(r)
        per_task = lambda a, b: jax.vmap(lambda q0, qd0: one(a, b, q0, qd0))(val_b.q0, val_b.qd0)
        return jnp.mean(jax.vmap(per_task)(alpha, beta), axis=1)
    return losses
g_ab = np.geomspace(2.0, 80.0, 4 if SMALL else 12)
A_, B_ = np.meshgrid(g_ab, g_ab)            # A_: alpha along columns, B_: beta along rows
t0 = time.perf_counter()
grid = np.asarray(drift_losses(1)(jnp.asarray(A_.ravel()), jnp.asarray(B_.ravel()))).reshape(A_.shape)
print(f"{grid.size} gain pairs x {len(val_b)} tasks in {time.perf_counter() - t0:.1f} s (compilation included)")
ib = np.unravel_index(np.nanargmin(grid), grid.shape)
print(f"best grid point alpha = {A_[ib]:.1f}, beta = {B_[ib]:.1f}: loss {grid[ib]:.3e}, x{res_b.val_initial / grid[ib]:.2f} "
      f"below the default (tuned: x{res_b.val_factor:.2f})")
print(f"alpha = {g_ab[-1]:.0f}, beta = {g_ab[0]:.0f} (fast root -2 alpha: s h = {-2 * g_ab[-1] * 0.02:.1f}): loss {grid[0, -1]:.1e}")
gains = {"default": (10.0, 10.0), "tuned": tuple(float(res_b.gains[k]) for k in ("plant.alpha", "plant.beta"))}
fine = {}
for s in (() if SMALL else (2, 4)):   # SMALL (the tests): the grid only, each substeps value is one more compilation
    fine[s] = np.asarray(drift_losses(s)(jnp.asarray([g[0] for g in gains.values()]), jnp.asarray([g[1] for g in gains.values()])))
print(f"\n{'plant step':>12s} " + " ".join(f"{k + ' gains':>15s}" for k in gains))
print(f"{'20 ms':>12s} {res_b.val_initial:15.3e} {res_b.val_final:15.3e}")
for s, v in fine.items():
    print(f"{20 / s:9.0f} ms " + " ".join(f"{x:15.3e}" for x in v) + f"   (x{res_b.val_initial / v[0]:.0f} below 20 ms, default gains)")
fig = plot.figure((6.2, 4.4)); ax = fig.subplots()
im = ax.pcolormesh(g_ab, g_ab, np.log10(np.clip(grid, 1e-3, 1e3)), cmap="viridis", shading="nearest")
fig.colorbar(im, ax=ax, label="log10 validation loss (clipped to [-3, 3])")
ax.plot(*gains["default"], "wo", label="default"); ax.plot(*gains["tuned"], "r*", ms=12, label="tuned")
ax.plot(A_[ib], B_[ib], "ws", mfc="none", label="best grid point")
ax.set_xscale("log"); ax.set_yscale("log"); ax.set_xlabel("alpha [1/s]"); ax.set_ylabel("beta [1/s]")
import matplotlib.ticker as mticker
for axis in (ax.xaxis, ax.yaxis):
    axis.set_major_locator(mticker.FixedLocator([2, 5, 10, 20, 50])); axis.set_major_formatter(mticker.ScalarFormatter())
    axis.set_minor_formatter(mticker.NullFormatter())
ax.legend(fontsize=8); ax.set_title("Baumgarte drift loss at a 20 ms RK4 step", fontsize=10)
fig
'''),
("md", r'''
The grid confirms that the descent did not miss much: the best of the 144 points is only 1.41 times below the
default, the tuned gains (30 steps) 1.31 times. The loss grows quickly away from the valley, and in the corner of
large $\alpha$ and small $\beta$ the stabilisation itself is unstable under RK4 (the diverged corner of the map, $1.2\cdot 10^{240}$).
Halving the plant step instead lowers the loss 321 times, and halving it again $91706/321 = 286$ times more: about
$2^8 = 256$ per halving, i.e. $\phi \propto h^4$, RK4's order. The drift is the integrator's truncation error; $\alpha, \beta$ only
decide how much of it is carried over from step to step. (At 0.56 µm the drift was harmless to begin with.)

## 2. Servo gains of `LagrangeCTC` (3.31) under mismatch and disturbance

The loss is $10^4$ times the time mean of $|\sigma|^2$ (so it reads in cm$^2$: a loss of 6.4 is an RMS servo error of
about 2.5 cm), plus $3\cdot 10^{-5}$ times the time mean of $|\Delta u/\Delta t|^2$, an input-rate penalty against aggressive
gains; sampled at 10 ms for 1.5 s, on tasks with masses off by up to 20 %, a 5 N push at 0.3 s on each free point's
$x$ and a random held force.
'''),
("code", r'''
prob_s = crane_servo_problem(**size)
print(prob_s.description, "| train tasks:", len(prob_s.train_tasks), "| samples:", prob_s.ts.size)
res_s = prob_s.run(steps=steps_s)
print(f"tuned in {res_s.wall_time:.1f} s: {res_s.initial_gains} -> { {k: float(v) for k, v in res_s.gains.items()} }")
print(f"validation loss {res_s.val_initial:.3e} -> {res_s.val_final:.3e} (x{res_s.val_factor:.1f} lower)")
plot.plot_tuning(res_s, title="servo gains K_alpha, K_beta: tracking loss")
'''),
("md", r'''
### Why the servo loss falls so much, and what stops it

Without integral action, a constant unmodelled force leaves a constant servo error inversely proportional to
$K_\beta$ (notebook 3 derives it: the model accelerates under the force difference as a free body would, and (3.31)
turns that acceleration into $\sigma = -\ddot\sigma_{model}/K_\beta$). Here there are two such forces, the weight error
of payload and connector and, after 0.3 s, the push (10 N on the 4 kg payload: $x_C$ off by $2.5\ \mathrm{m\,s^{-2}}/K_\beta$):

$$\sigma_\infty \approx \frac{1}{K_\beta}\bigl(2.5\ \mathrm{m\,s^{-2}}\cdot[t > 0.3\,\mathrm{s}],\; -g\,\delta_p,\; g(\delta_p - \delta_c),\; 0\bigr).$$

So the tracking term falls like $1/K_\beta^2$. The next cell evaluates, on the validation tasks, both loss terms at
the initial and the tuned gains and along the ray $K_\alpha = c\sqrt{K_\beta}$ through the tuned gains (damping ratio
$c/2$), and the time mean of $|\sigma_\infty|^2$ above as the static estimate of the tracking term. One jitted, vmapped
function of the public `closed_loop` and loss functions; it also returns the error histories for the figure after it.
'''),
("code", r'''
val = prob_s.val_tasks
@jax.jit
def servo_terms(k_alpha, k_beta):
    """(G,) gains -> (G, B, 3) [tracking_loss, input_rate_loss, the problem's loss] per validation task, (G, B, N) |sigma|(t)."""
    def one(ka, kb, q0, qd0, sp, pp, key):
        plant = dataclasses.replace(prob_s.plant, model=prob_s.plant.model.replace(params=pp))
        ctrl = dataclasses.replace(prob_s.controller, k_alpha=ka, k_beta=kb, servo=prob_s.controller.servo.replace(params=sp))
        r = jaxctc.closed_loop(plant, ctrl, q0, qd0, prob_s.ts, substeps=prob_s.substeps, key=key, throw=False,
                               options=jaxctc.LoopOptions(disturbance=prob_s.disturbance, disturbance_std=prob_s.disturbance_std))
        return jnp.stack([jaxctc.tracking_loss(r), jaxctc.input_rate_loss(r), prob_s.loss(r)]), jnp.linalg.norm(r.servo_error, axis=1)
    per_gain = lambda ka, kb: jax.vmap(lambda *task: one(ka, kb, *task))(val.q0, val.qd0, val.servo_params, val.plant_params, val.keys)
    return jax.vmap(per_gain)(k_alpha, k_beta)
w_track, w_rate = 1e4, 1e4 * 3e-9     # the problem's loss: 1e4 * (tracking_loss + 3e-9 * input_rate_loss) (its docstring)
ka0, kb0 = (float(res_s.initial_gains[k]) for k in ("controller.k_alpha", "controller.k_beta"))
ka1, kb1 = (float(res_s.gains[k]) for k in ("controller.k_alpha", "controller.k_beta"))
c = ka1 / np.sqrt(kb1)
ray = np.array([100.0, 400.0, 1600.0] if SMALL else [50.0, 100.0, 200.0, 400.0, 800.0, 1600.0, 3200.0, 6400.0])
KA, KB = np.r_[ka0, ka1, c * np.sqrt(ray)], np.r_[kb0, kb1, ray]
t0 = time.perf_counter()
terms, snorm = (np.asarray(x) for x in servo_terms(jnp.asarray(KA), jnp.asarray(KB)))
print(f"{KA.size} gain pairs x {len(val)} tasks in {time.perf_counter() - t0:.1f} s (compilation included)")
track, rate = w_track * terms[..., 0].mean(axis=1), w_rate * terms[..., 1].mean(axis=1)
print(f"check: the two weighted terms add up to the problem's loss to {np.max(np.abs(track + rate - terms[..., 2].mean(axis=1)) / terms[..., 2].mean(axis=1)):.0e} "
      f"(relative); the initial and tuned totals equal tune's validation losses to "
      f"{max(abs(track[0] + rate[0] - res_s.val_initial) / res_s.val_initial, abs(track[1] + rate[1] - res_s.val_final) / res_s.val_final):.0e}")
g = float(prob_s.plant.model.params["g"]); nom = prob_s.plant.model.params
d_p = np.asarray(val.plant_params["m_payload"]) / float(nom["m_payload"]) - 1
d_c = np.asarray(val.plant_params["m_P2"]) / float(nom["m_P2"]) - 1
t = np.asarray(prob_s.ts); push = 2 * 5.0 / float(nom["m_payload"]) * np.asarray(jax.nn.sigmoid((t - 0.3) / 0.02))
def static(kb):   # time mean of |sigma_inf|^2 over the validation tasks, times the loss weight
    return w_track * np.mean(push[None] ** 2 + (g * d_p[:, None]) ** 2 + (g * (d_p - d_c)[:, None]) ** 2) / kb**2
print(f"\n{'':22s} {'K_alpha':>8s} {'K_beta':>8s} {'tracking':>9s} {'(static)':>9s} {'ratio':>6s} {'rate':>7s} {'total':>7s}  RMS |sigma|")
for i, (ka, kb) in enumerate(zip(KA, KB)):
    lab = "initial" if i == 0 else "tuned" if i == 1 else f"ray, zeta = {c / 2:.2f}"
    print(f"{lab:22s} {ka:8.1f} {kb:8.1f} {track[i]:9.4f} {static(kb):9.4f} {track[i] / static(kb):6.3f} {rate[i]:7.4f} {track[i] + rate[i]:7.4f}  "
          f"{np.sqrt(track[i] / w_track) * 100:.2f} cm")
print(f"\ninitial -> tuned: total x{(track[0] + rate[0]) / (track[1] + rate[1]):.1f}; tracking x{track[0] / track[1]:.1f} "
      f"((K_beta ratio)^2 = {(kb1 / kb0) ** 2:.1f}), rate x{rate[1] / rate[0]:.2f} higher; "
      f"share of the rate term: {rate[0] / (track[0] + rate[0]):.0%} -> {rate[1] / (track[1] + rate[1]):.0%}")
j = 2 + int(np.argmin(track[2:] + rate[2:]))
print(f"lowest total on the ray: K_beta = {KB[j]:.0f}, {track[j] + rate[j]:.4f} (tuned: {track[1] + rate[1]:.4f})")
dt_s = float(prob_s.ts[1] - prob_s.ts[0])
print(f"sampled double integrator at {dt_s * 1e3:.0f} ms (docs/theory.md section 8): a = K_alpha dt = {ka1 * dt_s:.2f}, "
      f"b = K_beta dt^2 = {kb1 * dt_s**2:.3f}; on this ray stable up to K_beta = {(2 / c) ** 2 / dt_s**2:.0f} (a < 2)")
fig = plot.figure((6.5, 4.0)); ax = fig.subplots()
r_ = slice(2, None)
ax.loglog(KB[r_], track[r_], "o-", label="tracking term (measured)")
ax.loglog(KB[r_], [static(kb) for kb in KB[r_]], "k:", label="static estimate ~ 1/K_beta^2")
ax.loglog(KB[r_], rate[r_], "s-", label="input-rate term")
ax.loglog(KB[r_], track[r_] + rate[r_], "-", color="0.3", lw=2, label="total")
ax.plot([kb0, kb1], [track[0] + rate[0], track[1] + rate[1]], "r*", ms=12, label="initial, tuned")
ax.set_xlabel(f"K_beta (K_alpha = {c:.2f} sqrt(K_beta))"); ax.set_ylabel("validation loss terms")
ax.grid(True, which="both", alpha=0.3); ax.legend(fontsize=8); ax.set_title("servo loss along the ray through the tuned gains", fontsize=10)
fig
'''),
("md", r'''
At the initial gains the loss is almost all tracking error (the rate term is about 1 % of it), and that error is
the static one: the run is 18 % below the estimate at $K_\beta = 100$ (the slow loop takes a while to build the static
error up, after the start and after the push) and within 0.4 % of it at the tuned gains. Raising $K_\beta$ 6.2 times lowers the tracking term 31 times
(38 for a pure $1/K_\beta^2$), while the rate term, which grows with the gains (the loop answers the push and the random
force with faster input changes), grows 2.2 times; at the tuned point the two terms are about equal, which is where a
$1/K_\beta^2$ term and a growing one balance. Along the ray the total has its minimum near $K_\beta = 800$, about 10 % below
the tuned point (30 steps of adam(0.1) on the log gains had not quite arrived); beyond it the rate penalty wins.
The sample time is not what limits the gains here: at 10 ms the tuned gains are far inside the sampled double
integrator's stable region (on this ray up to $K_\beta \approx 21000$; notebook 5 puts them on the crane's 10 ms chart).
The tracking term alone keeps falling like $1/K_\beta^2$ along the whole ray (to $K_\beta = 6400$; measured over static
estimate 0.98 to 1.09 from $K_\beta = 400$ on); it is the input-rate penalty that sets the optimum. Integral action would remove
the static error itself.

## Before and after on a held-out task

The error history of the first validation task (its plant masses, the push and the random force of the tuning
problem), with the initial and the tuned servo gains: the two first rows of the call above.
'''),
("code", r'''
fig = plot.figure((7.0, 3.6)); ax = fig.subplots()
for i, lab in ((0, "initial gains"), (1, "tuned gains")):
    e = snorm[i, 0]
    ax.semilogy(t, np.maximum(e, 1e-16), label=f"{lab}: RMS {np.sqrt(np.mean(e**2)):.2e} m")
ax.axvline(0.3, color="0.5", ls=":", lw=1); ax.text(0.31, ax.get_ylim()[0] * 3, "push", fontsize=8)
ax.set_xlabel("time t [s]"); ax.set_ylabel("|σ| servo error [m]"); ax.legend(fontsize=8); ax.grid(True, which="both", alpha=0.3)
ax.set_title("held-out task: servo error before and after tuning", fontsize=10)
fig
'''),
("md", r'''
**Summary.** Gradient tuning through the whole closed loop (RK4 plant, the controller's hyper-matrix solves) lowers
the validation loss of both problems; positive gains are guaranteed by the parametrisation, and failing tasks
would be masked out of the batch mean instead of poisoning it (`TuneResult.masked`). How much it can lower a loss
depends on what the gains control: the servo gains set a static error $\propto 1/K_\beta$ and are limited only by the
input-rate penalty (16.5 times lower loss), while the Baumgarte gains act on a drift that the RK4 step sets
($\propto h^4$): they can only keep it from accumulating (1.31 times lower; a finer step does far more).
'''),
]

NOTEBOOKS = {
    "01_crane_ctc": NB1,
    "02_underactuated_discretization": NB2,
    "03_batch_task_sets": NB3,
    "04_gain_tuning": NB4,
}
