site_name: rodservo
site_description: Real-time visual shape servoing of elastic rods with two UR5 arms
docs_dir: docs
site_dir: site
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
nav:
  - Home: index.md
  - Using it:
      - The first day: first_day.md
      - The loop: loop.md
      - Commands: commands.md
      - Configuration: configuration.md
      - Every config key: config_reference.md
      - Perception: perception.md
      - Learned features: features.md
      - Robots: robots.md
      - A physical rod (MuJoCo): mujoco.md
      - Hardware: hardware.md
      - Live view: viewer.md
  - Safety:
      - Safety: safety.md
      - Fault matrix: faults.md
      - Troubleshooting: troubleshooting.md
  - Results and benchmarks:
      - results/index.md
      - Control: results/control.md
      - Perception: results/perception.md
      - Features: results/features.md
      - Simulator and loop timing: results/timing.md
  - The paper: paper_corrections.md
  - Library:
      - The pieces: library.md
      - API reference:
          - api/index.md
          - Simulator: api/simulator.md
          - Centerline: api/centerline.md
          - Estimators: api/estimators.md
          - MPC: api/mpc.md
          - Loop and policies: api/loop.md
          - Drivers: api/drivers.md
  - Development: development.md
