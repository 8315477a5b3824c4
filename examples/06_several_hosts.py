"""One batch evaluation over several processes (hosts) and their devices, with `jax.distributed`.

    python examples/06_several_hosts.py [--out DIR]        # one process (the default)

N processes (e.g. one per host, here 2 on one machine) start the same script with the same
coordinator address (the host:port of process 0) and their own process id::

    python examples/06_several_hosts.py --coordinator 10.0.0.1:4321 --num-processes 2 --process-id 0 &
    python examples/06_several_hosts.py --coordinator 10.0.0.1:4321 --num-processes 2 --process-id 1

(on a cluster that JAX detects, e.g. SLURM, the three options may be left out).  After
`jax.distributed.initialize`, `jax.devices()` lists the devices of every process; `jaxctc.evaluate`
shards each chunk's task axis over all of them and gathers the metrics, so every process holds
the whole result; process 0 alone prints and writes it.  On CPUs the processes exchange arrays
through JAX's gloo collectives (set below, before the first computation).
"""

import argparse
import os
import socket

import jax

jax.config.update("jax_enable_x64", True)
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--coordinator", help="host:port of process 0 (default: a free local port, one process)")
parser.add_argument("--num-processes", type=int, default=1)
parser.add_argument("--process-id", type=int, default=0)
parser.add_argument("--out", help="output folder (default $JAXCTC_EXAMPLES_OUT or ./jaxctc-out/examples)")
args = parser.parse_args()
if args.coordinator is None:  # one process on this machine: any free port
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        args.coordinator = f"127.0.0.1:{s.getsockname()[1]}"
jax.config.update("jax_cpu_collectives_implementation", "gloo")  # cross-process arrays on CPU
jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)

import jax.numpy as jnp  # noqa: E402

import jaxctc  # noqa: E402
from swing_arm import SMALL, output_folder, swing_arm  # noqa: E402

ex = swing_arm()
tasks = jaxctc.TaskSet.sample(ex, 8 if SMALL else 1024, seed=0, target_radius=0.3, param_spread=0.2)
ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=40.0, k_beta=400.0)
res = jaxctc.evaluate(jaxctc.Plant(ex.model), ctrl, tasks, jnp.arange(126) * 0.02, substeps=2, progress=False,
                      chunk_size=4 if SMALL else 256, metadata={"model": ex.name})
if jax.process_index() == 0:
    print(f"process {jax.process_index()} of {jax.process_count()}, {len(jax.devices())} device(s) in all")
    print(res.summary())
    print("result:", res.save(os.path.join(output_folder(), "06_several_hosts.npz"), overwrite=True))
jax.distributed.shutdown()
