site_name: jaxctc
site_description: Computed torque control of multibody systems in redundant coordinates, in JAX
docs_dir: docs
# the scripts and helpers under docs/ are sources, not pages
exclude_docs: |
  *.py
  *.sh
  /cli_reference.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes       # a section's index.md is the section's own page
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

hooks:
  - docs/_hooks.py        # notebooks/*.ipynb -> tutorials/, bench/RESULTS.md -> performance.md

plugins:
  - search
  - autorefs:
      link_titles: false      # a link's tooltip would name the private module an object is defined in
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false          # the notebooks are committed executed
      include_source: false
      cache: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:                       # see docs/_griffe_ext.py
              - docs/_griffe_ext.py:NamespaceSubpackages
              - docs/_griffe_ext.py:HashColonComments
            docstring_style: google
            docstring_options:                # jaxctc's sections are prose: "a, b: ..." lines, no types
              warnings: false
              returns_named_value: false
              returns_multiple_items: false
            show_root_heading: true
            show_root_full_path: true
            show_object_full_path: false
            show_source: false
            show_bases: false
            show_signature_annotations: false
            separate_signature: true
            line_length: 72
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_if_no_docstring: false
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - tutorials/index.md    # the hook (docs/_hooks.py) appends every notebooks/*.ipynb
  - How-to guides:
      - how-to/index.md
      - Your own mechanism: how-to/own-mechanism.md
      - Tasks as servo-constraints: how-to/servo-constraints.md
      - Choosing a method, reading statuses: how-to/methods-and-statuses.md
      - Closed loop with mismatch: how-to/closed-loop.md
      - Batch evaluation and result files: how-to/batch.md
      - Several devices and hosts: how-to/devices-and-hosts.md
      - Tuning gains: how-to/tuning.md
      - Stability charts: how-to/stability.md
      - The command line: cli.md
  - Theory: theory.md
  - Performance: performance.md
  - Faults and statuses: faults.md
  - Calibration table: calibration.md
  - API reference:
      - api/index.md
      - Models and tasks: api/model.md
      - Dynamics and simulation: api/dynamics.md
      - Inverse dynamics: api/inverse.md
      - Controllers and the closed loop: api/closed-loop.md
      - Task structure and stability: api/structure.md
      - Batches and tuning: api/batch.md
      - Statuses, errors, settings: api/status.md
      - jaxctc.models: api/models.md
      - jaxctc.natural: api/natural.md
      - jaxctc.plot: api/plot.md
