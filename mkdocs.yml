# The documentation site. Build with `make docs` (mkdocs build --strict); strictness is passed on
# the command line so that every build, local or CI, fails on a warning.
site_name: GalilAI suite
site_description: Out-of-task-distribution detection for transfer RL by causal active experimentation
docs_dir: docs
# The hook module lives next to the pages but is build code, not site content.
exclude_docs: |
  hooks/

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - media: "(prefers-color-scheme: light)"
      scheme: default
      toggle:
        icon: material/weather-night
        name: Switch to dark mode
    - media: "(prefers-color-scheme: dark)"
      scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Switch to light mode

markdown_extensions:
  - admonition
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]      # includes are named from the repository root, e.g. "examples/demo.py"
      check_paths: true     # a missing include fails the build instead of rendering nothing
  - tables
  - toc:
      permalink: true
  - attr_list
  - md_in_html

# Native MkDocs hooks (no plugin package): the factor tables are generated from the code.
hooks:
  - docs/hooks/galilai_tables.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/hooks/griffe_galilai.py  # relative to the repository root (where mkdocs runs)
            docstring_style: google
            show_source: false
            members_order: source
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Environments:
      - environments/index.md
      - Hopper: environments/hopper.md
      - Walker2d: environments/walker2d.md
      - HalfCheetah: environments/halfcheetah.md
      - Ant: environments/ant.md
      - Humanoid: environments/humanoid.md
      - HumanoidStandup: environments/humanoid-standup.md
      - Swimmer: environments/swimmer.md
      - Reacher: environments/reacher.md
      - Pusher: environments/pusher.md
      - InvertedPendulum: environments/inverted-pendulum.md
      - InvertedDoublePendulum: environments/inverted-double-pendulum.md
      - TriFinger push: environments/trifinger-push.md
      - Fetch push: environments/fetch-push.md
      - Your own robot: environments/your-robot.md
      - Detection on every robot: environments/detection.md
  - Detectors:
      - GalilAI: detectors/galilai.md
      - "GalilAI: which experiments detect": detectors/galilai-ablation.md
      - PNN baseline: detectors/pnn.md
      - Passive detectors: detectors/passive.md
      - Active vs passive: active-vs-passive.md
      - Your own detector: detectors/custom.md
  - Deployment with SB3: deployment.md
  - Reference policies and harm: policies.md
  - Benchmarking: benchmarking.md
  - Results: results.md
  - Reliability: reliability.md
  - Performance: performance.md
  - API reference:
      - galilai_envs: api/envs.md
      - galilai_detect: api/detect.md
      - Backends: api/backends.md
      - PNN: api/pnn.md
      - Passive detectors: api/passive.md
      - Benchmark harness: api/bench.md
      - SB3 integration: api/sb3.md
      - Policies and harm: api/policies.md
  - Changelog: changelog.md
