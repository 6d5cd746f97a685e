site_name: mtlfw
site_description: One network that detects objects and understands the road from a LiDAR scan
repo_name: mtlfw
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tasks, configs and sweeps: configs.md
  - Data sets: datasets.md
  - Plugins: plugins.md
  - Inference, export, 3D views: inference.md
  - Sparse convolution: sparse-ops.md
  - Loss balancers: balancers.md
  - Studies: studies.md
  - Localization: localization.md
  - Reliability and safety: reliability.md
  - Results: results.md
  - API reference: api.md
markdown_extensions:
  - admonition
  - tables
  - toc: {permalink: true}
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options: {show_source: false, members_order: source, docstring_style: sphinx, show_root_heading: true}
validation:
  links: {not_found: warn, anchors: warn, absolute_links: warn, unrecognized_links: warn}
