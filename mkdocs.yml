# The documentation site: `pip install -e '.[docs]' && mkdocs serve` (or `mkdocs build
# --strict`, as tests/test_docs.py does). The configuration reference is generated at build
# time by docs/hooks/config_reference.py; the API reference comes from the docstrings
# (mkdocstrings); the figures in docs/figures/ are made by benchmarks/figures.py.
site_name: bms-node
site_description: Battery state-of-charge service for EV packs (DPR model + EKPF on SocketCAN)
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

hooks:
  - docs/hooks/config_reference.py
  - docs/hooks/sphinx_roles.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_if_no_docstring: false

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Start: start.md
  - Guide:
      - The daemon: guide/daemon.md
      - node.yaml: guide/node-yaml.md
      - CAN contract and E2E: guide/can-contract.md
      - Signal map: guide/signal-map.md
      - A pack of series cells: guide/pack.md
      - Robustness and statuses: guide/robustness.md
      - Authenticated inputs: guide/security.md
      - Deployment with systemd: guide/deployment.md
      - Fleet back-testing on Dask: guide/fleet.md
  - Model and identification: model.md
  - Estimators and evaluation: estimators.md
  - Results: results.md
  - Development: development.md
  - Reference:
      - Configuration: reference/configuration.md
      - Python API: reference/api.md
