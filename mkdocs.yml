# The manual. Serve it with `clear-study docs`; build it with `clear-study docs --build DIR`
# (strict: a broken link or anchor fails, as in CI). The pages under reference/ and
# benchmarks.md are generated from the code at build time by docs/hooks/reference.py.
site_name: CLEAR Study
site_description: Crowdsourced human-feedback studies on robot behaviour, filtered with CLEAR
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: true
exclude_docs: |
  /hooks/
hooks:
  - docs/hooks/reference.py

theme:
  name: material
  # No web fonts: the manual needs no network to build or to read.
  font: false
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.highlight

plugins:
  - search

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

# Every page under docs/ must be in the nav (a page left out fails the strict build):
# add yours under its reader's section.
nav:
  - Home: index.md
  - Running a study:
      - Setup: study/setup.md
      - Platforms: study/platforms.md
      - Launching on Prolific: study/launch-prolific.md
      - Launching on Connect: study/launch-connect.md
      - Dashboard: study/dashboard.md
      - Exports: study/exports.md
      - Consent and privacy: study/consent-privacy.md
      - Checks: study/checks.md
      - Quality flags and agreement: study/quality.md
      - Data dictionary: study/data-dictionary.md
      - Synthetic crowd: study/synthetic-crowd.md
      - Rendering the videos: study/rendering.md
  - Participants' experience:
      - The flow: participants/flow.md
      - The videos: participants/video.md
      - Keyboard use: participants/keyboard.md
      - Accessibility: participants/accessibility.md
  - Teaching live:
      - The teach mode: teach/index.md
      - The told goal and the chart: teach/told-goal.md
  - Comparisons:
      - The compare mode: compare/index.md
  - The science:
      - The algorithm: science/algorithm.md
      - Interpretation options: science/options.md
      - Reference and engine: science/engine.md
      - Simulation (Table I): science/simulation.md
      - Teacher models: science/teachers.md
      - Reproduction: science/reproduction.md
      - Pretraining (Fig. 6): science/pretraining.md
      - Ground truth: science/ground-truth.md
      - Replay (Section V-B): science/replay.md
      - Baselines: science/baselines.md
      - Feedback filters: science/filters.md
      - The filter benchmark: science/benchmark-filters.md
  - Operations:
      - Deployment (docker compose, TLS): operations/deployment.md
      - PostgreSQL and workers: operations/postgresql.md
      - Backups: operations/backups.md
      - Running a study safely: operations/safety.md
      - Sessions, admin and input: operations/access.md
      - The Prolific client: operations/prolific.md
      - Bounded resources: operations/resources.md
      - Faults: operations/faults.md
      - How a label is saved: operations/label-path.md
  - Reference:
      - Command line: reference/cli.md
      - HTTP API: reference/http-api.md
      - Settings: reference/settings.md
  - Developing: developing.md
  - Benchmarks: benchmarks.md
