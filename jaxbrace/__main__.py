"""`python -m jaxbrace <command>`: the same as the `jaxbrace` command."""

from jaxbrace.experiments.cli import main

if __name__ == "__main__":
    main()
