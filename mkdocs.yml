# The documentation site: `mkdocs build --strict` (tests/test_docs.py) fails on a broken link,
# a missing anchor or page, or a page left out of the nav. Offline: the built-in theme only.
site_name: dp4rl
site_description: The 4D Diffusion Policy (DP4) as TorchRL components, and a robosuite recipe
docs_dir: docs
strict: true
theme:
  name: mkdocs
extra_javascript:
  - path: javascripts/mermaid.js   # draws the ```mermaid diagrams
    type: module
markdown_extensions:
  - tables
  - fenced_code
  - toc:
      permalink: true
nav:
  - Home: index.md
  - Architecture: architecture.md
  - Tutorial: tutorial.md
  - Data: data.md
  - Recording demonstrations: recording.md
  - Transforms: transforms.md
  - Encoders: encoders.md
  - World model: world_model.md
  - World model validation: world_model_validation.md
  - Policy and losses: policy.md
  - Configuration: config.md
  - Cluster: cluster.md
  - GPU check: device.md
  - Results: results.md
  - Grid budgets: results_budgets.md
  - Loss weights (validation): results_lambdas.md
  - Results (MetaWorld): results_metaworld.md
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
