site_name: lcv-swarm
site_description: Decentralised multi-robot control by a linear combination of vectors, tuned by Bayesian optimization
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, navigation.top, content.code.copy, search.suggest]
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            docstring_style: sphinx
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
exclude_docs: |
  hooks.py
  figures.py
nav:
  - Home: index.md
  - Tutorials:
      - Your first swarm: tutorials/first-swarm.md
      - The Python API: tutorials/python.md
      - Tuning P: tutorials/tuning.md
      - Hot-swapping parameters: tutorials/hot-swap.md
      - Rehearsing the hardware swap: tutorials/lab-rehearsal.md
      - Running on robots: tutorials/real-robots.md
  - How-to guides:
      - Install what you need: how-to/install.md
      - Write a lab inventory: how-to/inventory.md
      - Deploy to robot computers: how-to/deploy.md
      - Identities and trust: how-to/trust.md
      - Recordings and Foxglove: how-to/recordings.md
      - Run on a Dask cluster: how-to/cluster.md
      - Add a task: how-to/new-task.md
      - Add a driver or pose source: how-to/new-driver.md
  - Reference:
      - Commands at a glance: reference/commands.md
      - CLI: reference/cli.md
      - Python API: reference/api.md
      - Scenario parameters: reference/scenarios.md
      - Lab inventory: reference/inventory.md
      - The wire: reference/wire.md
  - Explanation:
      - Architecture: explanation/architecture.md
      - Controllers are data: explanation/controllers.md
      - Robots as processes: explanation/processes.md
      - Trust and the safety envelope: explanation/safety.md
      - Faults: explanation/faults.md
      - The paper, reproduced: explanation/paper.md
      - The paper's settings: explanation/experiments.md
      - Design notes: explanation/design.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md
