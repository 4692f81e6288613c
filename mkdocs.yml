site_name: Hinted Networks
site_description: Aerial visual localization with hinted pose regressors, trained on generated Sentinel-2 frames
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
  slurm/
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            docstring_style: sphinx
            merge_init_into_class: true
            show_if_no_docstring: false
validation:
  links:
    not_found: warn
    anchors: warn
nav:
  - Getting started: index.md
  - The generator: generator.md
  - Training: training.md
  - The farm: farm.md
  - sentinel-fetch: fetch.md
  - Experiments: experiments.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Localizing an image: localize.md
  - Settings reference: settings.md
  - Troubleshooting: troubleshooting.md
  - Conventions and layout: layout.md
  - Changes: changes.md
  - API reference:
      - protocols: reference/protocols.md
      - generator: reference/generator.md
      - trainer: reference/trainer.md
      - orchestration: reference/orchestration.md
