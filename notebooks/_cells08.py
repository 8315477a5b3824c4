"""Cell sources of notebook 08 (see build_notebooks.py).  ("md", text) or ("code", source)."""

import importlib.util
import os

_spec = importlib.util.spec_from_file_location("_cells_common", os.path.join(os.path.dirname(os.path.abspath(__file__)), "_cells.py"))
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
COMMON = _mod.COMMON

NB8 = [
("md", r'''
# 8. Input bounds: the crane with cables that only pull

The crane of notebook 1 hangs from three cables and is steered by a ducted fan. A cable can only pull: its
tension $F \ge 0$. Computed torque control as written in the source text returns whatever input the task
demands, and a fast downward move demands more than gravity gives, so it asks the cables to push. This
notebook shows what the unbounded controller would apply, what the bounded one does instead, how a priority
chooses which part of the task to keep, and how to screen a whole set of tasks before running any.

The mathematics is in `docs/theory.md`, section "Input bounds: saturation as temporary underactuation":
an input held at its bound is one input fewer, so for a while the system is more underactuated and the task is
relaxed.
'''),
("code", COMMON),
("md", r'''
## 1. The bounds the model carries

The `natural.Mechanism` builder bounds every cable tension below by 0 and leaves the fan thrust free. The
model carries them as `model.input_bounds`, a `jaxctc.InputBounds(lower, upper)`.
'''),
("code", r'''
import matplotlib.pyplot as plt
crane = models.get("crane")
model = crane.model
print("inputs:", model.names["u"])
print("lower:", np.asarray(model.input_bounds.lower), "| upper:", np.asarray(model.input_bounds.upper))
'''),
("md", r'''
## 2. A task that demands slack

The payload centre drops 0.8 m in 0.6 s (rest to rest, the smooth 9th-order step of the shipped task). Its
peak downward acceleration is $9.37 \cdot 0.8 / 0.6^2 \approx 20.8\ \mathrm{m/s^2}$, about twice $g$.
In a purely vertical move the only upward forces are the cable tensions, so all three tensions must be
negative while the payload falls faster than $g$. The unbounded `LagrangeCTC` (section 4A) applies exactly
that.
'''),
("code", r'''
p = dict(crane.servo.params)
fast = crane.servo.replace(params={**p, "target": p["start"] + jnp.array([0.0, -0.8, 0.0, 0.0]), "T": jnp.asarray(0.6)})
ts = jnp.arange(0.0, 1.0 if SMALL else 1.5, 0.01)
free = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, fast), crane.q0, crane.qd0, ts)
print("smallest tension the unbounded controller applies:", float(jnp.min(free.u[:, :3])), "N")
'''),
("md", r'''
## 3. The bounded controller

`LagrangeCTC(model, task, bounds="model")` solves, at every sample, the smallest change of the
servo-constraint accelerations that the bounded inputs can realise: a box-constrained least squares on the
affine map from $u$ to $\ddot\sigma$. When the unbounded input is inside the box it is returned unchanged,
bit for bit. `Trajectory.saturated` marks, per sample and input, the inputs held at a bound. Saturation is
not a failure: those steps have status SUCCESS, and the servo error shows the price. Below, the shaded
samples have at least one cable held at 0.
'''),
("code", r'''
bounded = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, fast, bounds="model"), crane.q0, crane.qd0, ts)
held = np.asarray(bounded.saturated).any(axis=1)
t = np.asarray(ts)

def shade(ax):
    ax.fill_between(t, 0, 1, where=held, color="0.85", transform=ax.get_xaxis_transform(), label="a cable held at 0")

fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
for i, name in enumerate(model.names["u"][:3]):
    axes[0].plot(t, np.asarray(free.u[:, i]), ls="--", color=f"C{i}", label=f"{name} unbounded")
    axes[0].plot(t, np.asarray(bounded.u[:, i]), color=f"C{i}", label=f"{name} bounded")
axes[0].axhline(0.0, color="k", lw=0.8); shade(axes[0])
axes[0].set(xlabel="t [s]", ylabel="tension [N]", title="cable tensions"); axes[0].legend(fontsize=7, ncol=2)
for name, tr, ls in (("unbounded", free, "--"), ("bounded", bounded, "-")):
    axes[1].semilogy(t, np.linalg.norm(np.asarray(tr.servo_error), axis=1) + 1e-16, ls=ls, label=name)
shade(axes[1]); axes[1].set(xlabel="t [s]", ylabel="|sigma|", title="servo error"); axes[1].legend(fontsize=8)
plt.tight_layout(); plt.show()
print("min applied tension:", float(jnp.min(bounded.u[:, :3])), "| share of samples held, per input:",
      np.asarray(bounded.saturated).mean(axis=0), "| statuses:", set(np.asarray(bounded.status).tolist()))
print("max |sigma| while saturated:", float(np.linalg.norm(np.asarray(bounded.servo_error), axis=1)[held].max()))
'''),
("md", r'''
## 4. Which part of the task to keep: `priority`

Without a priority the error is shared in least squares over the four servo-constraints: payload centre
$x_C$ and $z_C$, the connector's height $h$ above it, and the tilt. In the pure drop above only $z_C$ took
error: nothing else competes. Now the same drop while the payload tilts by 0.2 rad and the connector comes
0.1 m closer. With `priority=(i1, i2, ...)` the minimum is lexicographic: the error of row `i1` first, then
of `i2` while keeping it, and so on. Here $z_C$ (row 1) is put last, so the horizontal position, the connector
height and the tilt stay on their references while the cables are slack, and the height takes all the error.
'''),
("code", r'''
tilt = crane.servo.replace(params={**p, "target": p["start"] + jnp.array([0.0, -0.8, -0.1, 0.2]), "T": jnp.asarray(0.6)})
lsq = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, tilt, bounds="model"), crane.q0, crane.qd0, ts)
prio = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, tilt, bounds="model", priority=(0, 2, 3, 1)),
                          crane.q0, crane.qd0, ts)
rows = ("x_C", "z_C", "h", "tilt")
fig, axes = plt.subplots(1, 2, figsize=(11, 3.2), sharey=True)
for ax, tr, title in ((axes[0], lsq, "least squares"), (axes[1], prio, "priority (x_C, h, tilt, z_C)")):
    for i, name in enumerate(rows):
        ax.semilogy(t, np.abs(np.asarray(tr.servo_error[:, i])) + 1e-16, label=name)
    ax.fill_between(t, 0, 1, where=np.asarray(tr.saturated).any(axis=1), color="0.85", transform=ax.get_xaxis_transform())
    ax.set(xlabel="t [s]", title=title)
axes[0].set_ylabel("|sigma_i|"); axes[1].legend(fontsize=8)
plt.tight_layout(); plt.show()
for name, tr in (("least squares", lsq), ("priority", prio)):
    held_tr = np.asarray(tr.saturated).any(axis=1)
    print(f"{name:14s} max |sigma_i| while saturated (x_C, z_C, h, tilt):", np.abs(np.asarray(tr.servo_error))[held_tr].max(axis=0))
'''),
("md", r'''
A priority is a choice with consequences. Put the height $z_C$ *first* and the controller spends the free
inputs on a row it cannot meet while the cables are slack. The rows below it then lose their error dynamics
(3.31), and on this task the loop diverges: the status says so (`throw=False` lets us look).
'''),
("code", r'''
bad = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, tilt, bounds="model", priority=(1, 0, 2, 3)),
                         crane.q0, crane.qd0, ts, throw=False)
print(bad.summary())
'''),
("md", r'''
The same option exists on the higher-order controller, `DerivativeArrayCTC(..., bounds=, priority=)` (section
4D): there the least squares acts on the map from $u$ to the highest servo derivative of its law (theory
section "Input bounds", *The higher-order law*). And `Multipliers(bounds=...)` gives the bounded open-loop
inverse dynamics.

## 5. Screening a task set before running it

`jaxctc.feasibility(model, servo, tasks, ts)` solves the *unbounded* open-loop inverse dynamics of every task
of a `TaskSet` (vmapped, in chunks under one `jax.jit`) and compares the inputs with the bounds: which tasks
ever need a slack cable, when first, by how much, and for what share of the samples (theory section "Input
bounds", *Screening a task set*). Here: drops of 0.8 m with durations from 0.5 s to 1.6 s. By the estimate of
section 2 a drop needs slack when $9.37 \cdot 0.8 / T^2 > g$, i.e. for $T < 0.87$ s.
'''),
("code", r'''
durations = np.linspace(0.5, 1.6, 6 if SMALL else 23)
B = len(durations)
sp = {**{k: jnp.stack([jnp.asarray(v)] * B) for k, v in p.items()},
      "target": jnp.stack([p["start"] + jnp.array([0.0, -0.8, 0.0, 0.0])] * B), "T": jnp.asarray(durations)}
tasks = jaxctc.TaskSet(q0=jnp.stack([crane.q0] * B), qd0=jnp.stack([crane.qd0] * B), servo_params=sp)
t0 = time.perf_counter()
screen = jaxctc.feasibility(model, crane.servo, tasks, jnp.arange(0.0, 2.0, 0.01))
print(screen.summary(), f"({time.perf_counter() - t0:.1f} s, method {screen.method})")
print("estimate: slack needed for T <", round(float(np.sqrt(9.372 * 0.8 / 9.81)), 3), "s | flagged durations:",
      np.round(durations[~screen.feasible], 3))
fig, ax = plt.subplots(figsize=(6, 3.2))
ax.plot(durations, screen.u_min[:, :3].min(axis=1), "o-")
ax.axhline(0.0, color="k", lw=0.8); ax.axvline(np.sqrt(9.372 * 0.8 / 9.81), color="C3", ls=":", label="a = g")
ax.set(xlabel="duration T of the 0.8 m drop [s]", ylabel="smallest required tension [N]"); ax.legend()
plt.tight_layout(); plt.show()
'''),
("md", r'''
A flagged task is not lost: the bounded controller runs it, holding the cables at 0 while it must, and the
servo error shows how far the task is relaxed. `jaxctc.evaluate` reports this per task (`saturated_share`,
`u_min`, `servo_max_saturated`), and the command line prints them (`jaxctc evaluate --bounds ...`, see
docs/cli.md).
'''),
]

NOTEBOOKS = {"08_input_bounds": NB8}
