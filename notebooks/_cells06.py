"""Cell sources of notebook 06 (see build_notebooks.py).  ("md", text) or ("code", source)."""

import importlib.util
import os

_spec = importlib.util.spec_from_file_location("_cells_common", os.path.join(os.path.dirname(os.path.abspath(__file__)), "_cells.py"))
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
COMMON = _mod.COMMON

NB6 = [
("md", r'''
# 6. Your own mechanism, end to end

The notebooks 1 to 5 use the shipped models. This one starts from nothing: we describe a mechanism of our own,
give it a task, ask what the task demands before running anything, compute the inputs, close the loop against a
plant that differs from the model, evaluate a whole set of tasks, tune the gains and draw a stability chart. On
the way we walk into the two traps a newcomer meets first, a non-minimum-phase task and a task the inputs cannot
influence, and read what jaxctc says about them.

The mathematics is in `docs/theory.md`; the section numbers below are its sections. The same steps, as short
scripts, are in `examples/` (`python examples/01_inverse_dynamics.py`, ...).
'''),
("code", COMMON),
("md", r'''
## 1. Describe the mechanism

A motor at a fixed pivot $O$ turns an arm $O$–$A$; from the arm's end hangs a link $A$–$B$ that swings freely, with
a load at $B$. `jaxctc.natural.Mechanism` describes it in natural coordinates (docs/theory.md, section 1): every
free point gets its two coordinates, so $q = [x_A\; z_A\; x_B\; z_B]$ ($z$ up), every rigid bar becomes a
constraint $|r_2 - r_1|^2 - L^2 = 0$, and the mass matrix is constant. The motor is a `torque` on the arm,
reacting on the ground. Every number (masses, lengths, gravity) lands in `model.params`, so it can be changed,
vmapped and differentiated later.
'''),
("code", r'''
from jaxctc.natural import Mechanism

def build_mechanism(m_link=0.2, m_load=0.3):
    mech = Mechanism(name="swing_arm")
    mech.point("O", fixed=(0.0, 0.0))           # fixed: no coordinates
    mech.point("A"); mech.point("B")            # free: x_A, z_A, x_B, z_B
    mech.bar("O", "A", mass=1.0, length=0.4, name="arm")
    mech.bar("A", "B", mass=m_link, length=0.5, name="link")   # a uniform bar (inertia m L^2 / 12)
    mech.point_mass("B", m_load)
    mech.torque("arm", name="tau")              # the motor at O
    return mech

mech = build_mechanism()
model = mech.build()
q0 = jnp.array([0.0, -0.4, 0.0, -0.9])          # both bars hanging down, at rest
print("coordinates:", model.names["q"], "| inputs:", model.names["u"], "| constraints:", model.names["phi"])
print(model.dims(q0), "-> degrees of freedom:", model.dims(q0).dof, "with", model.dims(q0).l, "input: underactuated")
print("phi(q0) =", np.asarray(model.phi(q0, 0.0)), "\nM (constant) =\n", np.asarray(model.M(q0)))
'''),
("md", r'''
## 2. Give it a task

A task is a servo-constraint $\sigma(q, t) = 0$ (3.3), one per input: here the arm angle measured from the hanging
position, $\theta = \operatorname{atan2}(x_A, -z_A)$, follows a smooth rest-to-rest move from 0 to 0.6 rad in
1.5 s (`jaxctc.models.rest_to_rest`, four times continuously differentiable). The reference's numbers go into the
task's params (`start`, `target`, `T`): that is the form `jaxctc.TaskSet.sample` perturbs later.

Two practical points. Write the task as a plain function at the top level of a module or notebook cell (not
inside another function), so that compiled programs are reused when you call again. And wrap model, task and
initial state with `jaxctc.models.example`: it checks them against each other (shapes, one servo-constraint per
input, a start on the constraints) and gives an `Example` that every entry point takes like a shipped model.
'''),
("code", r'''
from jaxctc.models import example, rest_to_rest

def sigma_arm(q, t, ref):
    return jnp.arctan2(q[0:1], -q[1:2]) - rest_to_rest(t, ref["start"], ref["target"], ref["T"])

def sigma_tip(q, t, ref):                       # for section 3: the load's horizontal position
    return q[2:3] - rest_to_rest(t, ref["start"], ref["target"], ref["T"])

arm_task = jaxctc.ServoConstraint(sigma_arm, {"start": jnp.zeros(1), "target": jnp.full(1, 0.6), "T": jnp.asarray(1.5)})
tip_task = jaxctc.ServoConstraint(sigma_tip, {"start": jnp.zeros(1), "target": jnp.full(1, 0.2), "T": jnp.asarray(1.5)})
ex = example(mech, "arm", q0, None, 2.5, tasks={"arm": arm_task, "tip": tip_task})
print(ex.name, ex.dims, "| default task:", ex.default_task, "| sigma(q0, 0) =", np.asarray(ex.servo(ex.q0, 0.0)))
'''),
("md", r'''
## 3. Know before you run: `task_structure`

`jaxctc.task_structure` (docs/theory.md, section 8) finds, by automatic differentiation along the constrained
motion, at which time derivative the input first appears in each servo-constraint (the relative degree), whether
acceleration-level control applies (orthogonal realisation: relative degree 2) and what the task leaves free:
the *internal* or *zero dynamics*, the motion that remains when $\sigma \equiv 0$. Here two of the
$2(n - m) = 4$ states are fixed by the task; the other two are the link's swing.
'''),
("code", r'''
s_arm = jaxctc.task_structure(ex.model, ex.servo, ex.q0, ex.qd0)
print(s_arm)
print("phase:", s_arm.phase)
'''),
("md", r'''
"marginal": the zero dynamics have their eigenvalues on the imaginary axis ($\pm 4.6\,i$ rad/s, the swing of the
link about $A$). Following the arm angle is possible, but nothing in the task damps the swing; jaxctc does not
warn about it.

### Trap 1: a non-minimum-phase task

The natural wish is to move the *load* rather than the arm: let $x_B$ follow the reference. With a massive link
(here 0.2 kg) the zero dynamics of that task have a real eigenvalue in the right half-plane: to hold the load on
its path the link must turn away from it, faster and faster. Such a task is *non-minimum phase* (docs/theory.md,
section 8), and no causal inversion (inverse dynamics by any method, computed torque control) can follow it
without the internal motion blowing up. `task_structure` says so before anything runs, and `inverse_dynamics`
without `method=` refuses the task with a message that names the unstable eigenvalue:
'''),
("code", r'''
s_tip = jaxctc.task_structure(ex.model, tip_task, ex.q0, ex.qd0)
print(s_tip)
print("phase:", s_tip.phase)
ts = jnp.linspace(0.0, ex.t_final, 126 if SMALL else 501)
try:
    jaxctc.inverse_dynamics(ex.model, tip_task, ts, ex.q0, ex.qd0)
except ValueError as e:
    print("\nValueError:", e)
'''),
("md", r'''
What to do: change the output (the task), not the method. Tracking the arm (above) leaves only the undamped
swing. A load task becomes trackable when the link's mass sits at its ends: with a massless link the load is a
*flat* output of relative degree 4 (the torque reaches $x_B$ only through the link's angle: a tangential
realisation, docs/theory.md, section 4D, like the shipped cart-pole's tip task) with no internal dynamics left.
'''),
("md", r'''
### Trap 2: a task the inputs cannot influence

A servo-constraint that no input can move is the second classic mistake, usually a typo (the wrong coordinate) or
a wish the mechanism cannot grant. Here we ask the arm's radius $|r_A|$ to follow a reference, as if the arm were
telescopic: the bar constraint fixes $|r_A| = 0.4$ m, so the motor torque does not reach it at any derivative.
Three ways to see it: `task_structure` finds no relative degree (the servo-constraint "sees no input"), the
coupling matrix $\sigma_q N H$ of section 4A is zero (rank 0), and the acceleration-level method stops at the
first step with status TANGENTIAL (singular coupling). That status's message points to the derivative-array
method, which would be right for a tangential task (a massless link's tip); here `task_structure` has
already said that no order of derivative helps, so the task itself must change.
'''),
("code", r'''
def sigma_radius(q, t, ref):
    return jnp.sqrt(q[0:1] ** 2 + q[1:2] ** 2) - rest_to_rest(t, ref["start"], ref["target"], ref["T"])

radius_task = jaxctc.ServoConstraint(sigma_radius, {"start": jnp.full(1, 0.4), "target": jnp.full(1, 0.45), "T": jnp.asarray(1.5)})
try:   # max_order=4 (default 8) only to save time: the default says the same, later
    jaxctc.task_structure(ex.model, radius_task, ex.q0, ex.qd0, max_order=4)
except ValueError as e:
    print("task_structure -> ValueError:", e)
c = jaxctc.coupling(ex.model, radius_task, ex.q0)
print("coupling sigma_q N H =", np.asarray(c.matrix), "| rank", int(c.rank), "| tangential:", bool(c.tangential))
bad = jaxctc.inverse_dynamics(ex.model, radius_task, ts, ex.q0, ex.qd0, method=jaxctc.Multipliers(), throw=False)
print("\n" + bad.summary())
try:
    jaxctc.inverse_dynamics(ex.model, radius_task, ts, ex.q0, ex.qd0, method=jaxctc.Multipliers())
except jaxctc.SolverError as e:
    print("\nSolverError:", str(e)[:300], "...")
'''),
("md", r'''
## 4. Inverse dynamics

Back to the arm task. Without `method=`, `inverse_dynamics` applies the rule of docs/theory.md, section 4 to the
task structure (orthogonal and underactuated: the multiplier method of section 4A) and records the choice and its
reason in `stats`. `Trajectory.summary()` reads the result: statuses, the first failing step (none here), and the
worst servo and constraint residuals with the time at which they occur.
'''),
("code", r'''
t0 = time.perf_counter()
traj = jaxctc.inverse_dynamics(ex.model, ex.servo, ts, ex.q0, ex.qd0)
print(traj.summary())
print(f"({time.perf_counter() - t0:.1f} s, compilation included)")
plot.plot_snapshots(mech.drawing(), traj, ex.model.params, n=6, title="inverse dynamics: the arm moves 0.6 rad, the link swings")
'''),
("code", r'''
plot.plot_trajectory(traj, ex.model, which=("q", "u"), title="coordinates and motor torque")
'''),
("md", r'''
The torque first accelerates the arm, then brakes it, and ends at the static torque that holds arm and link at
0.6 rad; the link lags behind and keeps swinging after the move (the marginal zero dynamics of section 3).

## 5. Closed loop with a mismatched plant

A real plant never matches its model. `jaxctc.Plant` integrates its own model (here the load and the link 20 %
heavier) while `LagrangeCTC` computes the torque from the nominal one, with the stabilised servo-constraint
(3.31) and gains $k_\alpha$, $k_\beta$ (docs/theory.md, section 5), from noisy measurements. The heavier load
needs more torque than the model predicts; without integral action that shows as a constant offset of roughly the
missing torque over $k_\beta$ (in the task's units: radians).
'''),
("code", r'''
p = ex.model.params
plant = jaxctc.Plant(ex.model.replace(params={**p, "m_B": 1.2 * p["m_B"], "m_link": 1.2 * p["m_link"]}))
ts_cl = jnp.arange(126) * 0.02                 # 2.5 s at 50 Hz (the sample time of the chart in section 8)
rolls = {}
for k_alpha, k_beta in ((10.0, 25.0), (40.0, 400.0)):
    ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=k_alpha, k_beta=k_beta)
    rolls[k_alpha, k_beta] = jaxctc.closed_loop(plant, ctrl, ex.q0, ex.qd0, ts_cl, substeps=2,
                                                options=jaxctc.LoopOptions(noise_std=1e-4), key=jax.random.key(0))
    print(f"k_alpha = {k_alpha:g}, k_beta = {k_beta:g}:\n" + rolls[k_alpha, k_beta].summary() + "\n")
plot.plot_errors(rolls[40.0, 400.0], ex.model, title="closed loop, 20 % heavier load and link, k = (40, 400)")
'''),
("md", r'''
## 6. Batch evaluation of a task set

One run says little; `jaxctc.TaskSet.sample` draws many tasks around the default one (targets within 0.3 rad,
masses of each task's plant scaled by independent factors within $\pm 20$ %: the mismatch), and `jaxctc.evaluate`
runs all closed loops in one compiled, vmapped program, chunk by chunk (docs/theory.md, section 5). It keeps
per-task metrics and, on request, whole trajectories; `BatchResult.save` writes them to one file that
`jaxctc.load` reads back. A task that fails gets its status; it never changes another task's result.
'''),
("code", r'''
B = 8 if SMALL else 256
tasks = jaxctc.TaskSet.sample(ex, B, seed=0, target_radius=0.3, param_spread=0.2)
ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=40.0, k_beta=400.0)
t0 = time.perf_counter()
res = jaxctc.evaluate(jaxctc.Plant(ex.model), ctrl, tasks, ts_cl, substeps=2, keep=[0], progress=False,
                      metadata={"model": ex.name, "input_names": list(ex.model.names["u"])})
print(f"{B} tasks in {time.perf_counter() - t0:.1f} s (compilation included)\n")
print(res.summary())
path = res.save(os.path.join(OUT, "swing_arm_batch.npz"), overwrite=True)
back = jaxctc.load(path)
print("\nreloaded", path, "->", len(back), "tasks,", back.status_counts())
plot.plot_error_distribution(back, title=f"swing arm, {B} sampled tasks, LagrangeCTC (40, 400)")
'''),
("md", r'''
## 7. Tuning the gains

Everything above is differentiable, so the gains can be tuned by gradient descent on a closed-loop loss
(docs/theory.md, section 5): `jaxctc.tune` runs the loop for every training task, differentiates the batch-mean
`tracking_loss` with respect to $k_\alpha$, $k_\beta$ and applies an optax update per step. Held-out validation
tasks show whether the result generalises. We start from the soft gains (10, 25).
'''),
("code", r'''
import optax
train = jaxctc.TaskSet.sample(ex, 3 if SMALL else 32, seed=1, target_radius=0.3, param_spread=0.2)
val = jaxctc.TaskSet.sample(ex, 3 if SMALL else 32, seed=2, target_radius=0.3, param_spread=0.2)
soft = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=10.0, k_beta=25.0)
tuned = jaxctc.tune(jaxctc.Plant(ex.model), soft, train, ts_cl,
                    params_to_tune=["controller.k_alpha", "controller.k_beta"], optimizer=optax.adam(0.2),
                    steps=3 if SMALL else 40, val_tasks=val)
k_tuned = {k.split(".")[-1]: float(np.asarray(v)) for k, v in tuned.gains.items()}
print("tuned gains:", k_tuned, f"| validation loss {tuned.val_initial:.2e} -> {tuned.val_final:.2e} "
      f"({tuned.val_factor:.1f}x lower) in {tuned.wall_time:.1f} s")
plot.plot_tuning(tuned, title="tuning k_alpha, k_beta of LagrangeCTC on the swing arm")
'''),
("md", r'''
## 8. A stability chart

Gains that track well in simulation may still be unstable with the real sample time. `jaxctc.stability_chart`
(docs/theory.md, section 8) differentiates one sample of the loop (controller, zero-order hold, RK4 plant) at the
start and maps the spectral radius of that one-sample map over a grid of gains, in one compiled call, here at
the 20 ms sample time of the loops above. The
link's free swing keeps two multipliers on the unit circle to first order; the sampled feedback moves them just
inside (the hatched, stable region) or just outside (a radius like 1.0001: a swing that grows very slowly), while
gains too high for the sample time push the servo loop's own multipliers out.
'''),
("code", r'''
def make_controller(k_alpha, k_beta):
    return jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=k_alpha, k_beta=k_beta)

N, dt = (10 if SMALL else 60), 0.02
chart = jaxctc.stability_chart(ex.model, make_controller, ex.q0, ex.qd0, 0.0, dt,
                               {"k_alpha": np.linspace(1.0, 150.0, N), "k_beta": np.linspace(1.0, 1500.0, N)})
print(f"{chart.stable.mean():.0%} of the grid stable at dt = {dt} s")
for name, (ka, kb) in {"soft": (10.0, 25.0), "tuned": (k_tuned["k_alpha"], k_tuned["k_beta"]), "batch": (40.0, 400.0)}.items():
    print(f"{name:>6}:", jaxctc.sampled_stability(ex.model, make_controller(ka, kb), ex.q0, ex.qd0, 0.0, dt))
plot.plot_stability_chart(chart, points={"soft (10, 25)": (10.0, 25.0), "tuned": (k_tuned["k_alpha"], k_tuned["k_beta"]),
                                         "batch (40, 400)": (40.0, 400.0)}, title=f"swing arm, dt = {dt} s")
'''),
("md", r'''
On this mechanism nearly the whole grid sits just above 1: a spectral radius of 1.0001 per 20 ms sample means a
swing that grows by a factor $e$ in about 200 s, far slower than anything the task does, and is the price of a
link that nothing damps (the remedy would be a damper, `Mechanism.damper`, or a task that includes the swing).
What the chart shows sharply is the edge on the right, where $k_\alpha$ becomes too high for the sample time and
the servo loop itself goes unstable within a few samples.
'''),
("md", r'''
**Summary.** A mechanism of your own takes a dozen lines of `Mechanism`; `jaxctc.models.example` checks it and
makes it usable wherever a shipped model is. Before running, `task_structure` tells you whether the task is
realisable at acceleration level, what it leaves free and whether that is stable: a non-minimum-phase task (the
heavy link's tip) is refused with the unstable eigenvalue named, and a task no input reaches (the arm's radius)
shows as "sees no input", a zero coupling matrix and a TANGENTIAL status. Then `inverse_dynamics`, `closed_loop`
against a mismatched `Plant`, `evaluate` over a `TaskSet`, `tune` and `stability_chart` take it like any other
model, and `Trajectory.summary()` / `BatchResult.summary()` say in a few lines how each run went.
'''),
]

NOTEBOOKS = {"06_your_own_mechanism": NB6}
