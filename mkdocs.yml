# The reference pages in docs/, as a site: mkdocs build --strict (tests/test_docs.py builds it).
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
  - Certificate files: certificates.md
  - The method: method.md
  - The systems: systems.md
  - The quadruped: quadruped.md
  - The safe-gym command: cli.md
  - Benchmarks: benchmarks.md
  - Layout: layout.md
validation:
  links:
    not_found: warn
    absolute_links: warn
    unrecognized_links: warn
    anchors: warn
