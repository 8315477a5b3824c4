"""`python -m jaxctc`: the jaxctc command line."""

import sys

from .cli import main

sys.exit(main())
