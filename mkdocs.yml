# The reference pages in docs/ and the notebooks (docs/notebooks links ../notebooks), as a site: mkdocs build --strict (tests/test_docs.py builds it).
site_name: safe-gym
docs_dir: docs
site_dir: site
theme: mkdocs
strict: true
nav:
  - Home: index.md
  - Your own env: envs.md
  - The filter: filter.md
  - Training under the filter: training.md
  - Verification and evaluation: verification.md
  - Past one process (Ray): parallel.md
  - Certificate files: certificates.md
  - The method: method.md
  - The systems: systems.md
  - The quadruped: quadruped.md
  - The safe-gym command: cli.md
  - Benchmarks: benchmarks.md
  - Layout: layout.md
  - Notebooks:
      - The bicycle's safety filter: notebooks/01_bicycle_safety_filter.ipynb
      - The slip-wheel car: notebooks/02_slip_wheel_car.ipynb
      - The quadruped: notebooks/03_quadruped.ipynb
      - Your own env: notebooks/04_your_own_env.ipynb
plugins:
  - search
  - mkdocs-jupyter:
      execute: false          # rendered as stored, with their outputs (notebooks/execute.py)
      include: ["notebooks/*.ipynb"]
validation:
  links:
    not_found: warn
    absolute_links: warn
    unrecognized_links: warn
    anchors: warn
