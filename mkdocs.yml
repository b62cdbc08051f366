# The docs site: mkdocs serve (local preview), mkdocs build --strict (tests/test_docs.py runs it).
# Number tables in docs/ are generated: python tools/results_tables.py (never edit them by hand).
site_name: fnn_torch
site_description: Fuzzy-neural gain-scheduling multivariable manipulator control in PyTorch
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: light mode}

validation:
  links:
    anchors: warn           # a link to a missing heading fails the strict build too

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google   # the docstrings are prose; google style renders them as written
            docstring_options:
              warnings: false         # the docstrings are not held to one section syntax; links and refs stay strict
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            show_signature_annotations: true
            separate_signature: true

nav:
  - Home: index.md
  - Guides:
      - Training: guides/training.md
      - Evaluation: guides/evaluation.md
      - Your own arm: guides/own-arm.md
      - Bench to robot: guides/bench-to-robot.md
      - Export: guides/export.md
  - Numerics: numerics.md
  - Equations → code: equations.md
  - Results: results.md
  - Testing: testing.md
  - API reference:
      - fnn_torch.schema: api/schema.md
      - fnn_torch.model: api/model.md
      - fnn_torch.sim: api/sim.md
      - fnn_torch.control: api/control.md
      - fnn_torch.learn: api/learn.md
      - fnn_torch.eval: api/eval.md
      - fnn_torch.run: api/run.md
