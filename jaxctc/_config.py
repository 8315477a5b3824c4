"""float64 by default.

The direct-discretization Newton matrix is badly conditioned (cond ~ h^-5 for a relative-degree-4
output), and float32 gives wrong inputs, so jaxctc enables `jax_enable_x64` when imported.  Set
the environment variable ``JAXCTC_DISABLE_X64=1`` before importing jaxctc to keep JAX's float32
default (at your own risk).
"""

import os

import jax

ENV_VAR = "JAXCTC_DISABLE_X64"


def enable_x64() -> bool:
    """Enable float64 unless the user opted out; return whether x64 is on."""
    if os.environ.get(ENV_VAR, "").strip().lower() not in ("1", "true", "yes"):
        jax.config.update("jax_enable_x64", True)
    return bool(jax.config.jax_enable_x64)
