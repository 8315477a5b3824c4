"""Print the input-error table of README "Numerics you should know": the trolley crane's load task
(relative degree 4, tangential; 1 s move, 1.2 s horizon) against its closed-form inputs, for the
derivative array and direct discretization (BE, BDF2) from 16 ms to 0.25 ms, with the share of
samples the accuracy monitor flags ACCURACY_LOST.

    python docs/accuracy_table.py
"""

import jax
import jax.numpy as jnp
import numpy as np

import jaxctc
from jaxctc import models

tc = models.get("trolley_crane", T=1.0, t_final=1.2)
exact = jax.jit(jax.vmap(lambda t: tc.extras["exact_inputs"](t, tc.model.params, tc.servo.params)))
methods = {"derivative array": jaxctc.DerivativeArray(order=4, integrate=False),
           "BE": jaxctc.Discretization(scheme="be"), "BDF2": jaxctc.Discretization(scheme="bdf2")}
print("| h | " + " | ".join(f"{n}: error (ACCURACY_LOST)" for n in methods) + " |")
print("|---|" + "---|" * len(methods))
for h in (16e-3, 8e-3, 4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4):
    ts = jnp.asarray(np.arange(int(round(1.2 / h)) + 1) * h)
    ue = np.asarray(exact(ts))
    cells = []
    for m in methods.values():
        tr = jaxctc.inverse_dynamics(tc.model, tc.servo, ts, tc.q0, tc.qd0, method=m, throw=False)
        e = np.max(np.abs(np.asarray(tr.u) - ue) / np.abs(ue).max(axis=0))
        lost = np.mean(np.asarray(tr.status) == jaxctc.Status.ACCURACY_LOST)
        cells.append(f"{e:.1e} ({lost:.0%})")
    print(f"| {h * 1e3:g} ms | " + " | ".join(cells) + " |", flush=True)
