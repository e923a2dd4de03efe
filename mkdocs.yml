site_name: robustgrad
site_description: Heavy-tailed policy gradients, measured, and robust estimators of them put to the test (Garg et al., ICML 2021)
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
extra_javascript:
  - assets/katex/katex.min.js
  - javascripts/katex-init.js
extra_css:
  - assets/katex/katex.min.css
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_section_style: list
            filters: public
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            show_source: false
            show_root_heading: true
            members_order: source
markdown_extensions:
  - admonition
  - pymdownx.arithmatex:
      generic: true
  - tables
  - toc:
      permalink: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guide:
      - Wrap any torch optimizer: guide/optimizers.md
      - Probe the gradient tails: guide/probe.md
      - Clip advantages: guide/advantages.md
      - The reference PPO: guide/ppo.md
  - Integrations:
      - Stable-Baselines3: sb3.md
      - CleanRL: cleanrl.md
  - Results:
      - The evidence at 1M steps: RESULTS.md
      - Reproducing the paper: reproducing.md
      - The first reproduction (150k steps): early/README.md
      - The results store: results/README.md
  - Examples: examples.md
  - Benchmarks: benchmarks.md
  - Development: development.md
  - API reference: api.md
