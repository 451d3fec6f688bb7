# The docs site: `mkdocs build --strict` (pip install -e ".[docs]") fails on a broken link or a missing page.
site_name: spf
docs_dir: docs
site_dir: build/site
theme:
  name: material
strict: true
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Concepts: concepts.md
  - Wire format: wire.md
  - Deployment: deploy.md
  - Sweeps, TensorBoard, videos: experiments.md
  - Fidelity: fidelity.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Testing: testing.md
  - Security: security.md
