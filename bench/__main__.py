import sys

from ._flags import set_xla_flags

set_xla_flags()  # before jax is imported (bench/_flags.py)

from .run import main  # noqa: E402

sys.exit(main())
