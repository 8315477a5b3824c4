"""`python -m jaxctc`: the jaxctc command line."""

import sys

from ._cli import main

sys.exit(main())
