site_name: l4acados
site_description: Learned residual models (PyTorch, GPyTorch, JAX, any callable) in acados, and zero-order GP-MPC.
repo_name: l4acados
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _hooks/
  _tools/
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - User guide:
      - Getting started: getting-started.md
      - Concepts: concepts.md
      - Models: models.md
      - Zero-order GP-MPC: zero-order-gpmpc.md
      - Many controllers: batch.md
      - Studies: studies.md
      - Using your own acados: own-acados.md
      - Performance: performance.md
      - Troubleshooting: troubleshooting.md
  - API reference:
      - l4acados: api/l4acados.md
      - l4acados.models: api/models.md
      - l4acados.study: api/study.md
      - l4acados.errors: api/errors.md
  - Changelog: changelog.md

theme:
  name: material
  font: false  # system fonts: no Google Fonts request, the site works offline
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - toc.follow
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      primary: indigo
      toggle: {icon: material/brightness-4, name: Light mode}

hooks:
  - docs/_hooks/mkdocs_hooks.py

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            docstring_options:
              warn_missing_types: false
            docstring_section_style: table
            extensions:
              - docs/_hooks/rst_roles.py:RstRoles
            filters: ["!^_"]
            inherited_members: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            heading_level: 2
            show_if_no_docstring: false

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

extra_css:
  - stylesheets/extra.css

extra_javascript:
  - javascripts/mathjax-config.js
  - assets/mathjax/tex-chtml.js
