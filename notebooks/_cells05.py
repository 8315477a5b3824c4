"""Cell sources of notebook 05 (see build_notebooks.py).  ("md", text) or ("code", source)."""

import importlib.util
import os

_spec = importlib.util.spec_from_file_location("_cells_common", os.path.join(os.path.dirname(os.path.abspath(__file__)), "_cells.py"))
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
COMMON = _mod.COMMON

NB5 = [
("md", r'''
# 5. Know before you run: task structure, zero dynamics, stability charts

Three questions a user of computed torque control should answer before integrating anything
(docs/theory.md, section 8):

1. **Which inputs reach which outputs, at which derivative?** `jaxctc.task_structure` finds the relative degree
   of every servo-constraint by autodiff along the constrained motion, the realisation (orthogonal: all
   relative degrees 2; tangential: above 2) and the dimension $2(n-m) - \sum_i r_i$ of the internal dynamics.
2. **Is the motion the task leaves free stable?** The *zero dynamics* are the motion with $\sigma \equiv 0$ on
   the constraint manifold. `task_structure` linearises it at the given state (by `jax.jacfwd`) and returns its
   eigenvalues; a task with an eigenvalue in the right half-plane is *non-minimum phase*: causal inversion
   diverges, and `inverse_dynamics` / `closed_loop` warn before they run.
3. **Which gains are stable at my sample time and computational delay?** `jaxctc.sampled_stability`
   differentiates one sample of the closed loop (controller, zero-order hold, RK4 plant) and returns the
   multipliers; `jaxctc.stability_chart` does it for a whole grid of gains in one compiled call.
'''),
("code", COMMON),
("md", r'''
## 1. Task structure of every shipped model and task

At each model's initial state (at rest, on the start of its task). The relative degrees come from Taylor-mode
autodiff of the constrained dynamics; the zero-dynamics eigenvalues from the linearisation restricted to
$\{\varphi = 0, \varphi' = 0, \sigma^{(j)} = 0,\ j < r_i\}$.
'''),
("code", r'''
names = ["cartpole"] if SMALL else list(models.available())   # CI (SMALL): one model
t0 = time.perf_counter()
structures = {}
for name in names:
    ex = models.get(name)
    for task, servo in ex.tasks.items():
        ts_ = structures[name, task] = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0)
        print(f"{name:>13} / {task:<13} {ts_}")
print(f"({time.perf_counter() - t0:.1f} s, compilation included)")
'''),
("md", r'''
The crane's general task (payload centre, connector height, tilt) leaves a two-dimensional internal motion:
an undamped swing (purely imaginary pair). The cart-pole's collocated task (cart position) leaves the pendulum
swinging at $\sqrt{g/L}$; its tip task with a massless rod has relative degree 4 and no internal dynamics (the tip
is a flat output). The trolley crane's load, the planar arm's and the five-bar's tips leave nothing free.

## 2. The cart-pole tip: massless versus massive pole

With a uniform bar of mass $\bar m$ the bar's rotary inertia couples the cart force into the tip's acceleration,
so the relative degree drops from 4 to 2 and a two-dimensional internal motion appears. Linearised at the
hanging pole, $-\tfrac{\bar m L^2}{6}\,\ddot\theta + S g\,\theta = 0$ with $S = (\bar m/2 + m_{tip}) L$ (the
model's docstring): the eigenvalues are $\pm\sqrt{6 S g / (\bar m L^2)}$, real, one unstable: the task is
non-minimum phase, and *more* unstable the lighter the bar.
'''),
("code", r'''
m_bars = [0.2] if SMALL else [0.0, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0]
L, m_tip, g = 0.5, 0.3, 9.81
rows = []
for mb in m_bars:
    cp = models.get("cartpole", m_bar=mb)
    s = jaxctc.task_structure(cp.model, cp.tasks["noncollocated"], cp.q0, cp.qd0)
    closed = np.sqrt(6 * (mb / 2 + m_tip) * L * g / (mb * L**2)) if mb > 0 else np.nan
    rows.append((mb, s.relative_degree[0], s.internal_dimension, s.zero_dynamics_eigenvalues, s.phase, closed))
    print(f"m_bar = {mb:5.2f}: relative degree {s.relative_degree}, internal dimension {s.internal_dimension}, "
          f"eigenvalues {np.round(s.zero_dynamics_eigenvalues, 6)}, phase {s.phase}, "
          f"closed form +-{closed:.6f}")
fig = plot.figure((6.0, 3.4)); ax = fig.subplots()
mb_ = np.array([r[0] for r in rows if r[0] > 0]); lam_ = np.array([r[3].real.max() for r in rows if r[0] > 0])
fine = np.geomspace(min(mb_) / 1.5, max(mb_) * 1.5, 100)
ax.loglog(fine, np.sqrt(6 * (fine / 2 + m_tip) * L * g / (fine * L**2)), "-", label="closed form sqrt(6 S g / (m_bar L^2))")
ax.loglog(mb_, lam_, "o", label="task_structure: unstable eigenvalue")
ax.set_xlabel("bar mass m_bar [kg]"); ax.set_ylabel("unstable zero-dynamics eigenvalue [1/s]")
ax.grid(True, which="both", alpha=0.3); ax.legend(fontsize=8); ax.set_title("cart-pole tip task: non-minimum phase", fontsize=10)
fig
'''),
("md", r'''
`inverse_dynamics` checks this once, outside jit, before it integrates anything:
'''),
("code", r'''
cp = models.get("cartpole", m_bar=0.2)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always", jaxctc.NonMinimumPhaseWarning)
    tr = jaxctc.inverse_dynamics(cp.model, cp.tasks["noncollocated"], jnp.linspace(0.0, 0.6, 61), cp.q0, cp.qd0,
                                 method=jaxctc.Multipliers(), throw=False)
for w in caught:
    print(type(w.message).__name__, ":", w.message)
x_tip_angle = np.arctan2(np.asarray(tr.q[:, 2] - tr.q[:, 0]), -np.asarray(tr.q[:, 3] - tr.q[:, 1]))
print("pole angle [rad] at t = 0, 0.2, 0.4, 0.6 s:", x_tip_angle[::20], "(the tip follows, the pole runs away)")
'''),
("md", r'''
## 3. Stability of the sampled loop: the double integrator in scaled gains

`LagrangeCTC` on a unit mass is exactly $u = -K_\alpha \dot x - K_\beta x$ sampled with zero-order hold. Its
one-sample map depends on the gains only through $a = K_\alpha\,\Delta t$, $b = K_\beta\,\Delta t^2$; the
characteristic polynomials are $z^2 - (2 - a - b/2) z + (1 - a + b/2)$ without delay and
$z^3 - 2 z^2 + (1 + a + b/2) z + (b/2 - a)$ with one sample of delay. With an exact model the crane's four servo
loops are, to a good approximation, four such double integrators, so its chart in $(a, b)$ should look the same.
'''),
("code", r'''
unit = jaxctc.Model(mass=jnp.eye(1), forces=lambda q, qd, t, p: jnp.zeros(1), inputs=jnp.eye(1))
unit_servo = jaxctc.ServoConstraint(lambda q, t, p: q)
def make_unit(k_alpha, k_beta):
    return jaxctc.LagrangeCTC(unit, unit_servo, k_alpha=k_alpha, k_beta=k_beta)
N = 24 if SMALL else 100
a_grid, b_grid = np.linspace(0.01, 3.0, N), np.linspace(0.01, 5.0, N)
fig = plot.figure((10.0, 4.0)); axes = fig.subplots(1, 2)
for ax, delay in zip(axes, (0, 1)):
    ch = jaxctc.stability_chart(unit, make_unit, jnp.zeros(1), jnp.zeros(1), 0.0, 1.0,
                                {"k_alpha": a_grid, "k_beta": b_grid}, options=jaxctc.LoopOptions(delay=delay))
    plot.plot_stability_chart(ch, ax=ax, title=f"double integrator, delay {delay} (dt = 1: axes are a, b)")
    ax.set_xlabel("a = k_alpha dt"); ax.set_ylabel("b = k_beta dt^2")
    print(f"delay {delay}: {ch.stable.mean():.1%} of the grid stable")
fig
'''),
("md", r'''
One sample of computational delay shrinks the stable region to a small fraction of the undelayed one (the shares
printed above): the classic price of a digital controller that needs a sample to compute.

## 4. Stability charts of `LagrangeCTC` on the crane

The crane of Fig. 3.1 with an exact model, at rest on its task, at two sample times, without and with one sample
of delay. Each chart is one call of `stability_chart` (vmapped over the grid, one compilation per delay; the
sample time is traced, so both sample times share it).
'''),
("code", r'''
crane = models.get("crane")
def make_crane(k_alpha, k_beta):
    return jaxctc.LagrangeCTC(crane.model, crane.servo, k_alpha=k_alpha, k_beta=k_beta)
N = 12 if SMALL else 80
ka, kb = np.linspace(1.0, 300.0, N), np.linspace(1.0, 20000.0, N)
charts = {}
delays = (0,) if SMALL else (0, 1)   # CI (SMALL): one compilation
fig = plot.figure((10.5, 4.0 * len(delays))); axes = np.asarray(fig.subplots(len(delays), 2)).reshape(len(delays), 2).T
for i, dt in enumerate((0.005, 0.02)):
    for j, delay in enumerate(delays):
        t0 = time.perf_counter()
        ch = charts[dt, delay] = jaxctc.stability_chart(crane.model, make_crane, crane.q0, crane.qd0, 0.0, dt,
                                                        {"k_alpha": ka, "k_beta": kb}, options=jaxctc.LoopOptions(delay=delay))
        print(f"dt = {dt*1e3:4.1f} ms, delay {delay}: {ch.spectral_radius.size} points in {time.perf_counter() - t0:.2f} s, "
              f"{ch.stable.mean():.1%} stable, radius {ch.spectral_radius.min():.5f} .. {ch.spectral_radius.max():.3f}")
        plot.plot_stability_chart(ch, ax=axes[i, j], title=f"crane, dt = {dt*1e3:g} ms, delay {delay}")
fig
'''),
("md", r'''
Two things show. First, the servo loops: the unstable region grows with $\Delta t$ and with the delay, as for the
double integrator (the same shapes in $(K_\alpha \Delta t, K_\beta \Delta t^2)$). Second, the internal swing of
the payload: its multipliers sit at $|z| \approx 1$ (the zero dynamics are undamped, $\pm 11.3\,i$ rad/s), and the
sampled feedback pushes them slightly *outside* the unit circle at low gains and slightly inside at high gains,
so the stable (hatched) region is bounded from below too. The multipliers at one point:
'''),
("code", r'''
s = jaxctc.sampled_stability(crane.model, make_crane(20.0, 100.0), crane.q0, crane.qd0, 0.0, 0.01)
print(s)
print("multipliers:", np.round(s.multipliers, 5))
zd = structures.get(("crane", "general")) or jaxctc.task_structure(crane.model, crane.servo, crane.q0, crane.qd0)
print("exp(zero-dynamics eigenvalue * dt):", np.round(np.exp(zd.zero_dynamics_eigenvalues * 0.01), 5))
'''),
("md", r'''
## 5. A tuned gain pair on the chart

`tune` (notebook 4) minimises a tracking loss under mass mismatch and disturbances; it knows nothing about the
multipliers. Where do its gains land on the 10 ms chart of the exact-model loop?
'''),
("code", r'''
from jaxctc.models import crane_servo_problem
prob = crane_servo_problem()
k_init = {k.split(".")[-1]: float(np.asarray(getattr(prob.controller, k.split(".")[-1]))) for k in prob.params_to_tune}
if SMALL:   # CI: the tuning itself is notebook 4's test; here only the chart and its markers
    k_tuned = dict(k_init)
else:
    res = prob.run(steps=30)
    k_tuned = {k.split(".")[-1]: float(np.asarray(v).ravel()[0]) for k, v in res.gains.items()}
print("initial", k_init, "-> tuned", k_tuned)
dt = float(prob.ts[1] - prob.ts[0])
N = 12 if SMALL else 80
ch = jaxctc.stability_chart(crane.model, make_crane, crane.q0, crane.qd0, 0.0, dt,
                            {"k_alpha": np.linspace(1.0, 150.0, N), "k_beta": np.linspace(1.0, 6000.0, N)})
for lab, k in (("initial", k_init), ("tuned", k_tuned)):
    print(lab, jaxctc.sampled_stability(crane.model, make_crane(k["k_alpha"], k["k_beta"]), crane.q0, crane.qd0, 0.0, dt))
plot.plot_stability_chart(ch, points={"initial gains": (k_init["k_alpha"], k_init["k_beta"]),
                                      "tuned by jaxctc.tune": (k_tuned["k_alpha"], k_tuned["k_beta"])},
                          title=f"crane, dt = {dt*1e3:g} ms: gains before and after tuning")
'''),
("md", r'''
**Summary.** Before running: `task_structure` gives relative degrees, internal dimension and the zero dynamics
(non-minimum-phase tasks are flagged, and warned about by `inverse_dynamics` and `closed_loop`); `sampled_stability`
and `stability_chart` give the multipliers of the sampled loop with its real sample time and delay, exactly for
the double integrator and, for the crane, close to it in scaled gains plus the nearly marginal internal swing.
'''),
]

NOTEBOOKS = {"05_stability": NB5}
