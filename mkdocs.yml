site_name: GoalCycle3D on MuJoCo
site_description: >-
  An open rebuild of the task space and agent of "Learning Robust Real-Time Cultural
  Transmission without Human Data" on MuJoCo, dm_control, JAX and MCAP.
docs_dir: docs
site_dir: site
exclude_docs: |
  make_images.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - The suite: suite.md
  - Recording, videos and probes: recording.md
  - Human studies: studies.md
  - The agent: agent.md
  - Training: training.md
  - Evaluation: evaluation.md
  - Speed: speed.md
  - Layout: layout.md
  - API reference: api.md
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            members_order: source
            docstring_style: null
            show_root_heading: true
            heading_level: 2
