# The documentation site: `make docs` (mkdocs build --strict -d build/site); .ci/run builds it after
# `make test`, so a broken link or a page missing from the nav fails CI.
site_name: pbrl
site_description: Population-based RL training and adversarial-policy attacks as a distributed service
docs_dir: docs
site_dir: build/site
use_directory_urls: false
theme:
  name: mkdocs
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - def_list
  - attr_list
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Using it:
      - The service: service.md
      - Training and presets: training.md
      - Deployment: deployment.md
      - Security: security.md
  - What it found:
      - The reproduction: reproduction.md
      - Committed results: results/reproduce-push/summary.md
      - How the results were made: results/reproduce-push/README.md
  - How it works:
      - Architecture: architecture.md
      - Faults and bad input: faults.md
      - Reproducibility: reproducibility.md
      - The games: environments.md
      - The database: schema.md
      - Benchmarks: benchmarks.md
  - Glossary: glossary.md
