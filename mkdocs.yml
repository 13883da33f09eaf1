site_name: jaxchain
site_description: A differentiable, vectorised simulator of plastic sliding-chain conveyors in JAX, and the identification of its parameters
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  gen_cli.py

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

hooks:
  - docs/gen_cli.py   # fills docs/cli.md from jaxchain's argparse parser at every build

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
              warn_missing_types: false   # types live in the signatures, where there are any
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: false

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - User guide:
      - Dataset format: data-format.md
      - Model equations and parameters: parameters.md
      - Command line: cli.md
      - GPUs and several devices: gpu.md
  - Studies:
      - Implementation decisions: model.md
      - Hysteresis identification: hysteresis.md
      - Friction identification: friction.md
      - Closing the loop: close-loop.md
      - "Closing the loop: material": close-loop-material.md
      - "Close-loop report: rig-example": close-loop-rig-example.md
      - Experiments: experiments.md
      - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - API reference: api.md
  - Changelog: changelog.md
