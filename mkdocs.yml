# The documentation site: `make docs` builds it into site/ (git-ignored) with --strict, so a
# broken link or reference, a missing include or a public name without a docstring fails.
site_name: kbmap_torch
site_description: Kinematic Bézier Maps for PyTorch — learn, re-learn and invert robot forward kinematics exactly from samples.
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _hooks/
  *.json
  *.log

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

hooks:
  - docs/_hooks/api_reference.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/_hooks/griffe_docstrings.py:DocstringCleanup
            docstring_style: google
            docstring_section_style: list
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: false
            merge_init_into_class: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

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
  - Concepts: concepts.md
  - What you can rely on: guarantees.md
  - Architecture: ARCHITECTURE.md
  - How-to guides:
      - Learn a URDF arm: howto/learn-urdf-arm.md
      - Calibrate a real robot: howto/calibrate.md
      - Calibrate from a tracker export: howto/tracker-export.md
      - Re-learn after a tool change: howto/tool-change.md
      - IK on a learned model: howto/ik.md
      - A KB-Map inside an nn.Module: howto/nn-module.md
  - API reference: api/index.md
  - Benchmarks: benchmarks.md
  - Paper reproduction:
      - How to reproduce: reproduction.md
      - Results (Section IV): results/results.md
  - Development: development.md
  - Changelog: changelog.md
  - Licences and citation: licences.md
