# `make docs` builds the site with --strict into docs/_site; `make docs-serve` serves it on
# 127.0.0.1:8000. The command-line and spec references are generated from the code (hooks.py).
site_name: lit_safety
site_description: Ensembles of vision-based safety control filters
docs_dir: pages
site_dir: _site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
hooks:
  - hooks.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [..]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
nav:
  - Home: index.md
  - User guide:
      - Data: guide/data.md
      - Backbones: guide/backbones.md
      - Members: guide/members.md
      - Sweeps: guide/sweeps.md
      - Ensembles: guide/ensembles.md
      - Statistics: guide/statistics.md
      - The safety filter: guide/safety-filter.md
      - The closed loop: guide/closed-loop.md
      - Several machines: guide/machines.md
      - Extending: guide/extending.md
      - Determinism: guide/determinism.md
      - Development: guide/development.md
  - Reference:
      - Command line: reference/cli.md
      - Spec files: reference/specs.md
      - Python API: reference/api.md
  - Evidence:
      - What the evidence says: evidence/index.md
      - Experiments: evidence/experiments.md
      - The members' recipe: evidence/member-recipe.md
      - What limits the members: evidence/data-limit.md
