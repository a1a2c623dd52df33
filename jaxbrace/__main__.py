"""`python -m jaxbrace <command>`: the same as the `jaxbrace` command."""

import sys

from jaxbrace.experiments.cli import main

if __name__ == "__main__":
    sys.exit(main())
