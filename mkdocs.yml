# The documentation site: `make docs` builds it (strict: a broken link, anchor or include is an
# error) into build/site/, offline and in a few seconds. The CLI reference is generated from
# the click commands by mkdocs-click; the pictures are rendered by docs/figures.py.
site_name: ipmap
site_description: Robot recordings to cost maps and training data for iPlanner-style planners
docs_dir: docs
theme:
  name: material
  # no web fonts: the site builds and reads without a network
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
nav:
  - Home: index.md
  - Command line:
      - Guide: cli.md
      - Reference: cli-reference.md
  - Concepts:
      - Terrain, ESDF and cost: concepts.md
      - Conventions: conventions.md
  - Data:
      - Sources: sources.md
      - Formats: formats.md
  - Projects and Ray: projects.md
  - Training and evaluation: training.md
  - Architecture: architecture.md
  - Extending ipmap: extending.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md
exclude_docs: |
  figures.py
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
  - pymdownx.snippets:
      # docs/changelog.md includes the repository's CHANGELOG.md
      base_path: ["."]
      check_paths: true
  - mkdocs-click
