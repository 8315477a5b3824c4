"""XLA CPU settings for the benchmark only (set before jax initialises its backend; jaxctc imposes
none), used by `python -m bench` and the standalone workloads (`python -m bench.w6`):

- no YNNPACK fusions: XLA otherwise hands the many tiny reductions / dots of the unrolled step
  to YNNPACK kernels, which cost ~1.5x more CPU time on the W1 step than XLA's own loop fusions
  (measured, bench/NOTES.md); results are unchanged (checked against the CasADi and NumPy runs);
- XLA's classic loop emitters instead of the newer fusion emitters (`jaxctc.COMPILER_OPTIONS`,
  here for every program, the jax.jit of the benchmark's own functions too): -15 % CPU time on
  the W1 step (bench/NOTES.md, "XLA CPU flags"); same results;
- one host device per core, so that W1 can also be run with the batch sharded over the cores
  ("jaxctc_sharded"), the counterpart of CasADi's map(B, "thread", cores).

Users can set the same XLA_FLAGS themselves.  Flags already in XLA_FLAGS are kept.
"""

import os

from jaxctc._config import COMPILER_OPTIONS, add_xla_flags

FLAGS = {"xla_cpu_experimental_ynn_fusion_type": "", **COMPILER_OPTIONS,
         "xla_force_host_platform_device_count": os.cpu_count() or 1}


def set_xla_flags() -> None:
    """Add the benchmark's XLA flags to the environment's XLA_FLAGS (those already set win)."""
    add_xla_flags(FLAGS)
