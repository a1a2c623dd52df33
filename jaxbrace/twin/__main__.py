"""`python -m jaxbrace.twin`: regenerate results/mujoco/."""

from .report import main

if __name__ == "__main__":
    main()
