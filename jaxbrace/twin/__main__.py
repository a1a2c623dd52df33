"""`python -m jaxbrace.twin`: regenerate results/mujoco/ (same as `jaxbrace twin`)."""

from jaxbrace.experiments.twin_report import main

if __name__ == "__main__":
    raise SystemExit(main())
