site_name: jaxftc
site_description: Friction compensation as active fault-tolerant control, in JAX
strict: true
docs_dir: docs
exclude_docs: |
  hooks/
  regenerate.py
  examples/
  identify/
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
hooks:
  - docs/hooks/cli_reference.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - griffe_public_redundant_aliases
              - docs/hooks/rest_markup.py:RestMarkup
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: false
            show_root_full_path: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The model: model.md
  - Plants: plants.md
  - Estimators: estimators.md
  - Monte Carlo: montecarlo.md
  - Tuning and co-design: tuning.md
  - Which estimator? (compare): compare.md
  - Identification from a record: identify.md
  - Export to the controller: export.md
  - Performance: performance.md
  - Errors and exit codes: errors.md
  - Command line: cli.md
  - Python API:
      - jaxftc: api/jaxftc.md
      - jaxftc.plants: api/plants.md
      - jaxftc.estimators: api/estimators.md
      - jaxftc.friction: api/friction.md
      - jaxftc.nlga: api/nlga.md
      - jaxftc.lqr: api/lqr.md
      - jaxftc.scenario: api/scenario.md
      - jaxftc.records: api/records.md
      - jaxftc.distribution: api/distribution.md
      - jaxftc.rollout: api/rollout.md
      - jaxftc.names: api/names.md
      - jaxftc.streams: api/streams.md
      - jaxftc.export: api/export.md
      - jaxftc.noise: api/noise.md
      - jaxftc.metrics: api/metrics.md
      - montecarlo: api/montecarlo.md
      - tuning: api/tuning.md
      - identification: api/identification.md
  - Changelog: changelog.md
validation:
  anchors: warn
  unrecognized_links: warn
  omitted_files: info
