site_name: swarmlink
site_description: Drone teams that avoid each other using only the radio they already carry.
docs_dir: docs
site_dir: out/site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

nav:
  - Home: index.md
  - Use:
      - Simulation: simulation.md
      - Real autopilots: real-autopilot.md
      - Deploying on a companion: deploy.md
      - Ground station: ground-station.md
      - Safety and security: safety.md
      - Radio drivers and bring-up: radios.md
      - Campaigns: campaigns.md
  - Results:
      - results/index.md
      - Campaign results: results/campaigns.md
      - Benchmark results: results/benchmarks.md
      - Record of earlier runs: results/record.md
  - Design: design.md
  - API reference:
      - api/index.md
      - Core: api/core.md
      - Companion: api/companion.md
      - Autopilot link: api/autopilot.md
      - Radio drivers: api/radio-drivers.md
      - Ground: api/ground.md
      - Simulation harness: api/sitl-harness.md

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true

exclude_docs: |
  results/data/
