# The documentation site: `pip install -e '.[docs]' && mkdocs build --strict` (or `mkdocs serve`).
# Reference pages (settings, CLI, REST / OpenAPI, gRPC, SDK) and the model card are generated from the code
# at build time by docs/hooks.py; nothing in them is copied by hand. tests/test_docs_site.py builds the site
# strictly and runs the guides' runnable blocks against a real `lcd serve`.
site_name: LCD descriptor service
site_description: Learned cross-domain descriptors for 2D-3D matching, as a deployable service
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks.py
use_directory_urls: false
validation:
  anchors: warn        # a link to a heading that does not exist fails the strict build
hooks:
  - docs/hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    primary: indigo
  font: false          # no Google Fonts: the site works offline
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
          paths: [build/docs-src]    # docs/hooks.py links the lcd.* namespace there (pyproject's package-dir)
          options:
            show_source: false
            show_root_heading: true
            heading_level: 2
            docstring_style: google
            docstring_options:
              warn_missing_types: false      # shapes and dtypes are in the prose: "(N, D) float32"
              warn_unknown_params: false     # "cert, key: PEM files ..." documents two parameters at once
            members_order: source
            show_signature_annotations: false
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - From your phone scan to a live pose: guides/captures.md
      - Localize photos in a scanned room: guides/localize.md
      - Track a camera live: guides/track.md
      - RGB-D frames in a map of clouds: guides/rgbd.md
      - Build training data from your scans: guides/datasets.md
      - Train and export: guides/training.md
      - Fit the model to your room: guides/adapt.md
      - Register two scans: guides/registration.md
      - Place recognition: guides/place-recognition.md
      - Depth completion: guides/depth.md
      - Deploy: guides/deploy.md
      - Many places in one deployment (sites): guides/sites.md
      - Secure a deployment: guides/security.md
      - Operate: guides/operate.md
  - Reference:
      - REST API: reference/rest.md
      - gRPC API: reference/grpc.md
      - Python SDK: reference/sdk.md
      - Command line: reference/cli.md
      - Settings: reference/settings.md
      - Errors: reference/errors.md
  - Model:
      - Model card: model/card.md
      - Training study: model/study.md
      - Evaluation results: model/evaluation.md
      - Known gaps: model/known-gaps.md
  - Explanation:
      - Architecture: explanation/architecture.md
      - The service: explanation/service.md
  - Development: development.md
  - Changes: changelog.md
