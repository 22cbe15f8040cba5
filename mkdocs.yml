# The guide, built by `make docs` (mkdocs build --strict into site/); its packages are the `docs` extra.
site_name: hetdat
site_description: Heterogeneous distributed average tracking, in process and on real networked processes
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 3

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

# The study folders' data (their report.md and figures are pages and images of the site) and the
# figures' PDF twins are not the site's.
exclude_docs: |
  study/**/*.pdf
  study/**/*.csv
  study/**/*.toml
  study/main/
  study/layer/
  study/asymmetric/
  study/*/main/
  study/*/asymmetric/

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn

nav:
  - Home: guide/index.md
  - Guide:
      - The scenario file: guide/scenario.md
      - Time model and convergence: guide/time-model.md
      - Impairments: guide/impairments.md
      - Networked runs: guide/networked.md
      - Security: guide/security.md
      - Faults: guide/faults.md
      - Sweeps and the report: guide/sweeps.md
      - Deployment on several hosts: guide/deployment.md
      - Algorithms and their corrections: guide/algorithms.md
      - Reading the benchmarks: guide/benchmark-notes.md
  - Python API: guide/python-api.md
  - Reference: reference/api.md
  - Benchmarks: guide/benchmarks.md
  - Studies:
      - Sensing versus communication: study/report.md
      - Under stream version 2, what moved: study/stream-2.md
      - The study in docs/study/digital: study/digital/report.md
      - The former study at dt = 1 ms: study/dt-1e-3/README.md
      - Its report: study/dt-1e-3/report.md
  - Architecture: architecture.md
  - Decisions: decisions.md
  - Algorithms (the paper): ALGORITHMS.md
