import os
import sys

# XLA CPU settings for the benchmark only (set before jax is imported; jaxctc imposes none):
# - no YNNPACK fusions: XLA otherwise hands the many tiny reductions / dots of the unrolled step
#   to YNNPACK kernels, which cost ~1.5x more CPU time on the W1 step than XLA's own loop fusions
#   (measured, bench/NOTES.md); results are unchanged (checked against the CasADi and NumPy runs);
# - XLA's classic loop emitters instead of the newer fusion emitters: -15 % CPU time on the W1
#   step (bench/NOTES.md, round 4); same results;
# - one host device per core, so that W1 can also be run with the batch sharded over the cores
#   ("jaxctc_sharded"), the counterpart of CasADi's map(B, "thread", cores).
# Users can set the same XLA_FLAGS themselves.  Flags already in XLA_FLAGS are kept.
_flags = os.environ.get("XLA_FLAGS", "")
for _name, _value in (("--xla_cpu_experimental_ynn_fusion_type", ""), ("--xla_cpu_use_fusion_emitters", "false"),
                      ("--xla_force_host_platform_device_count", str(os.cpu_count() or 1))):
    if _name not in _flags:
        _flags += f" {_name}={_value}"
os.environ["XLA_FLAGS"] = _flags.strip()

from .run import main  # noqa: E402

sys.exit(main())
