# The documentation site, built from docs/ with plain MkDocs (no plugins, nothing fetched):
#   mkdocs build --strict -d /tmp/lpvcert-site      (tests/test_docs_site.py does the same)
site_name: lpvcert
site_description: Offline certification of quasi-LPV model predictive control, and a runtime that runs only what is certified
docs_dir: docs
site_dir: build/site          # build/ is git-ignored
use_directory_urls: false
strict: true
theme:
  name: mkdocs
  highlightjs: false
  navigation_depth: 3
exclude_docs: |
  make_api.py
validation:
  omitted_files: warn
  not_found: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Start here: index.md
  - File formats:
      - Model files: model-file.md
      - Certificates: certificate.md
      - Run files: run-file.md
  - The command line: cli.md
  - Methods and runtime:
      - Velocity form (Chapter 4): velocity.md
      - Exact iterations (Appendix A): exact.md
      - Campaigns: campaign.md
  - Python:
      - Internals and interfaces: internals.md
      - API reference: api.md
