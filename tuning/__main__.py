"""`python -m tuning JOB`: the same as `jaxbrace tune JOB`."""

import sys

from .cli import main

sys.exit(main())
