"""Cell sources of notebook 07 (see build_notebooks.py).  ("md", text) or ("code", source)."""

import importlib.util
import os

_spec = importlib.util.spec_from_file_location("_cells_common", os.path.join(os.path.dirname(os.path.abspath(__file__)), "_cells.py"))
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
COMMON = _mod.COMMON

NB7 = [
("md", r'''
# 7. A task with unstable internal dynamics: stable inversion

The tip of a cart-pole whose rod has mass is a task that every causal method fails on: the motion the task leaves
free (the zero dynamics, docs/theory.md section 8) is unstable, so marching forward in time makes it grow without
bound. Yet a bounded input exists. It is non-causal: it starts before the tip moves (pre-actuation) and settles
after the tip stops. This notebook finds it with `jaxctc.stable_inversion`, a boundary-value problem over the whole
move (docs/theory.md, section "Stable inversion"), and then follows it in closed loop with `jaxctc.FeedforwardCTC`
on a plant whose pendulum is 5 % heavier than the model's.
'''),
("code", COMMON),
("md", r'''
## 1. What the task demands

`models.get("cartpole", m_bar=0.2)` gives the rod a mass of 0.2 kg. The task `"noncollocated"` asks the tip (not the
cart, which the force pushes) to follow a rest-to-rest move of 0.5 m. `task_structure` linearises the motion at the
start and reports the eigenvalues of what the task leaves free: a pair $\pm\lambda$, a saddle. The positive one
means the task is non-minimum phase.
'''),
("code", r'''
ex = models.get("cartpole", m_bar=0.2)
servo = ex.tasks["noncollocated"]
st = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0, 0.0)
print(st)
lam = float(st.unstable_eigenvalues.real.max())
print(f"unstable zero-dynamics eigenvalue {lam:.2f} 1/s: a deviation grows by e every {1e3 / lam:.0f} ms")
h = 0.02 if SMALL else 0.01
ts = jnp.asarray(np.arange(int(round(ex.t_final / h)) + 1) * h)
'''),
("md", r'''
## 2. The causal attempt

`inverse_dynamics` without a method refuses the task and names the way out. Forcing a causal method (the derivative
array, docs/theory.md section 4D) shows why: the input it computes grows like $e^{\lambda t}$ until it is no longer
a finite number.
'''),
("code", r'''
try:
    jaxctc.inverse_dynamics(ex.model, servo, ts, ex.q0, ex.qd0)
except ValueError as e:
    print("refused:", " ".join(str(e).split())[:300], "...")
with warnings.catch_warnings():
    warnings.simplefilter("ignore", jaxctc.NonMinimumPhaseWarning)
    rc = jaxctc.inverse_dynamics(ex.model, servo, ts, ex.q0, ex.qd0, method=jaxctc.DerivativeArray(), throw=False)
u_c = np.asarray(rc.u[:, 0])
bad = np.flatnonzero(np.asarray(rc.status) != jaxctc.Status.SUCCESS)
print(f"causal inverse: largest finite |u| = {np.nanmax(np.abs(u_c[np.isfinite(u_c)])):.3g} N; "
      f"first failure at t = {float(ts[bad[0]]) if bad.size else None} s, status {jaxctc.Status(int(rc.status[bad[0]])).name if bad.size else '-'}")
'''),
("md", r'''
## 3. The stable inverse

`stable_inversion` extends the grid by a preview (here 1 s) on both sides, holds the task at its end values there,
and solves the whole trajectory at once: a second-order collocation of the equations of motion, the constraints and
the task at every node, with boundary conditions that fix the stable motion at the start and the unstable motion at
the end (docs/theory.md, section "Stable inversion"). A preview is long enough when $e^{-\lambda T}$ is small; a
shorter one gives a `PreviewWarning` with the preview needed. The solver works on the banded Jacobian, so a long
grid costs memory in proportion to its length.
'''),
("code", r'''
t0 = time.perf_counter()
r = jaxctc.stable_inversion(ex.model, servo, ts, ex.q0, ex.qd0, preview=1.0, structure=st)
print(f"solved in {time.perf_counter() - t0:.1f} s (with compilation); status", jaxctc.Status(int(r.status.max())).name,
      f"after {int(r.stats['iterations'][0])} Newton iterations")
print(f"peak |u| = {float(jnp.max(jnp.abs(r.u))):.3f} N, servo residual on the grid {float(jnp.max(jnp.abs(r.servo_error))):.1e} m, "
      f"grid from {float(r.t[0]):.2f} s to {float(r.t[-1]):.2f} s")
t, u = np.asarray(r.t), np.asarray(r.u[:, 0])
early = t < float(ts[0])
print(f"before ts[0] the input already reaches {np.max(np.abs(u[early])):.3f} N (pre-actuation)")
'''),
("code", r'''
import matplotlib.pyplot as plt
fig, ax = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
ax[0].plot(t, u, label="stable inverse")
ax[0].plot(np.asarray(ts)[: len(u_c)], np.clip(u_c, -3, 3), "--", label="causal (clipped at +-3 N)")
ax[0].set_ylim(-3, 3); ax[0].set_ylabel("force u, N"); ax[0].legend(loc="upper left")
tip = np.asarray(jax.vmap(lambda q: q[2])(r.q))
ax[1].plot(t, tip, label="tip x"); ax[1].plot(t, np.asarray(r.q[:, 0]), label="cart x")
ax[1].set_ylabel("position, m"); ax[1].set_xlabel("t, s"); ax[1].legend(loc="upper left")
for a in ax:
    a.axvline(float(ts[0]), color="k", lw=0.8); a.axvline(float(ts[-1]), color="k", lw=0.8)
ax[0].set_title("the input starts before ts[0] (vertical lines: the task's grid)")
plt.tight_layout(); plt.show()
'''),
("md", r'''
## 4. Closed loop with a model error

`FeedforwardCTC` applies the stable inverse as a feedforward, $u = u_{ref}(t) - K (x - x_{ref}(t))$, with a constant
LQR gain $K$ from the linearisation at the final rest state (docs/theory.md, section "Stable inversion"). The plant
below has its pendulum (rod, its inertia and the tip mass) 5 % heavier than the model. A causal computed torque
controller (`LagrangeCTC`, docs/theory.md section 5) on the same plant follows the tip by integrating the unstable
zero dynamics and diverges.
'''),
("code", r'''
p = dict(ex.model.params)
plant = ex.model.replace(params={**p, **{k: 1.05 * p[k] for k in ("m_tip", "m_pendulum", "J_pendulum")}})
with warnings.catch_warnings():
    warnings.simplefilter("ignore", jaxctc.NonMinimumPhaseWarning)
    fb = jaxctc.closed_loop(plant, jaxctc.FeedforwardCTC(ex.model, servo, r), r.q[0], r.qd[0], r.t, substeps=2)
    lag = jaxctc.closed_loop(plant, jaxctc.LagrangeCTC(ex.model, servo), ex.q0, ex.qd0, ts, substeps=2, throw=False)
e_fb = np.abs(np.asarray(fb.servo_error[:, 0]))
st_l = np.asarray(lag.status)
print(f"FeedforwardCTC: status {jaxctc.Status(int(np.max(np.asarray(fb.status)))).name}, max |tip error| {1e3 * e_fb.max():.2f} mm, "
      f"after the move {1e3 * e_fb[t > float(ts[-1])].max():.2f} mm")
first = np.flatnonzero(st_l != 0)
print(f"LagrangeCTC: statuses {sorted({jaxctc.Status(int(s)).name for s in np.unique(st_l)})}, "
      f"failing from t = {float(ts[first[0]]) if first.size else None} s")
'''),
("code", r'''
fig, ax = plt.subplots(figsize=(8, 3))
ax.semilogy(t, np.maximum(e_fb, 1e-12), label="FeedforwardCTC, 5 % heavier pendulum")
e_l = np.abs(np.asarray(lag.servo_error[:, 0]))
ax.semilogy(np.asarray(ts), np.where(np.isfinite(e_l), np.maximum(e_l, 1e-12), np.nan), label="LagrangeCTC (causal)")
ax.axvline(float(ts[0]), color="k", lw=0.8); ax.set_ylim(1e-8, 1e3)
ax.set_xlabel("t, s"); ax.set_ylabel("|tip error|, m"); ax.legend(); plt.tight_layout(); plt.show()
'''),
("md", r'''
**Summary.** `task_structure` names the unstable eigenvalue of a non-minimum-phase task, and `inverse_dynamics`
refuses the task instead of blowing up. `stable_inversion` gives the bounded input, which starts before the task
moves. `FeedforwardCTC` follows it in closed loop: with a 5 % heavier pendulum the tip error stays at the millimetre
level, while the causal controller diverges within the first second. The closed loop runs on the extended grid, which
starts the preview before the task.
'''),
]

NOTEBOOKS = {"07_stable_inversion": NB7}
