site_name: drift
site_description: >-
  Gymnasium environments for manipulation with viewpoint selection (two xArm7 arms in MuJoCo)
  and DRIFT rank modulation for diffusion policies, with DRIFT-DAgger.
docs_dir: docs
site_dir: build/site
strict: true
exclude_docs: |
  *.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Home: index.md
  - Environments: environments.md
  - drift_policy: policy.md
  - DRIFT-DAgger: dagger.md
  - Results: results.md
  - Performance: performance.md
  - Multi-GPU: multi-gpu.md
  - LeRobot: lerobot.md
  - robosuite: robosuite.md
  - Reproducing the paper: reproducing.md
  - Changelog: changelog.md
  - API reference:
      - drift_envs: api/drift_envs.md
      - drift_policy: api/drift_policy.md
      - drift_policy.dagger: api/dagger.md
      - drift_policy.diffusion: api/diffusion.md
      - drift_experiments: api/drift_experiments.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/griffe_roles.py:SphinxRoles
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: ["!^_"]
