site_name: torch_gpis
site_description: Gaussian process implicit surfaces for shape estimation and grasping, batched in PyTorch
repo_name: torch_gpis
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
nav:
  - Home: index.md
  - Installation: install.md
  - User guide:
      - The GP model: model.md
      - Units and scale: units.md
      - Frames and conventions: conventions.md
      - The robot: robot.md
      - Grasp episodes: episodes.md
      - Evaluation records: evaluation.md
      - Command line: cli.md
      - Experiments: experiments.md
  - API reference:
      - Overview: api/index.md
      - Core: api/core.md
      - sensing: api/sensing.md
      - gp: api/gp.md
      - shapes: api/shapes.md
      - geometry: api/geometry.md
      - control: api/control.md
      - sim: api/sim.md
      - evaluation: api/evaluation.md
      - experiments: api/experiments.md
extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
