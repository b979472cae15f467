# The manual: `make docs-site` builds it into site/ with `mkdocs build --strict`, so that a
# broken link, a missing page or a docstring mkdocstrings cannot render fails `make test`.
site_name: shapdrive
site_description: A deep-RL driving policy explains itself with SHAP and random forests.
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

exclude_docs: |
  screenshot.py
  hooks.py

hooks:
  - docs/hooks.py

nav:
  - Home: index.md
  - Scenarios and training: scenarios.md
  - Recording: recording.md
  - Analysis:
      - analysis.md
      - "Outcomes: why did it crash?": outcomes.md
      - The comparison report: compare/compare.md
      - Adding a stage: pipeline.md
  - Service and page: service.md
  - Timelines: timelines.md
  - Your own model:
      - own-model.md
      - "The DQN against the PPO": compare_ppo/compare.md
  - At scale: scale.md
  - Security: security.md
  - Known limits: limits.md
  - Benchmarks:
      - benchmarks.md
      - The full report: benchmarks-report.md
  - API reference:
      - reference/index.md
      - "The manifest: manifest.json": reference/manifest.md
      - infra: reference/infra.md
      - recorder: reference/recorder.md
      - analyzer: reference/analyzer.md
      - service: reference/service.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_submodules: true
            show_source: false
            members_order: source
            heading_level: 2
            show_root_heading: true
            show_root_full_path: true
