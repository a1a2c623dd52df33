site_name: jaxbrace
site_description: Differentiable JAX dynamics and interaction control of a robotic scoliosis brace
repo_url: ""
docs_dir: docs
site_dir: site
strict: true
# The docs never import-and-run the experiments: the API reference is read from the
# source by griffe (mkdocstrings), the CLI pages and the findings table are filled in by
# docs/hooks.py from the parser and from results/reproduction/summary.json, and the
# tutorials are rendered (executed, figures saved) by `python docs/render_tutorials.py`.
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
  griffe_comments.py
  render_tutorials.py
  tutorials/*.py

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    scheme: default

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/griffe_comments.py:TrailingComments
            docstring_style: null
            show_source: false
            show_labels: false
            show_root_heading: true
            show_root_full_path: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            show_if_no_docstring: false
            heading_level: 3

nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Concepts: concepts.md
  - Tutorials:
      - Simulate PIC and NPIC: tutorials/01_simulate.md
      - Tune gains by gradient: tutorials/02_tune.md
      - Monte Carlo over patients: tutorials/03_monte_carlo.md
      - Identify and control a patient: tutorials/04_patient.md
      - The MuJoCo twin and the FE torso: tutorials/05_twin.md
  - Commands:
      - Overview: commands/index.md
      - reproduce: commands/reproduce.md
      - hold: commands/hold.md
      - twin: commands/twin.md
      - closed-loop: commands/closed-loop.md
      - tune: commands/tune.md
      - bench: commands/bench.md
      - mc: commands/mc.md
      - sweep: commands/sweep.md
      - scaling: commands/scaling.md
      - reliability: commands/reliability.md
      - patient: commands/patient.md
  - API reference:
      - Overview: api/index.md
      - Configs and types: api/configs.md
      - Kinematics and dynamics: api/dynamics.md
      - Control and estimation: api/control.md
      - Patient identification: api/identification.md
      - Closed loop and metrics: api/simulate.md
      - Sensors and plants: api/sensors.md
      - Status, safety and faults: api/safety.md
      - Devices and linear algebra: api/devices.md
      - The MuJoCo twin: api/twin.md
      - tuning: api/tuning.md
  - Launch on many devices and hosts: launch.md
  - Findings: findings.md
  - Contributing: contributing.md
  - Layout: layout.md
  - Changelog: changelog.md
