# The documentation site: `mkdocs build --strict -f docs/mkdocs.yml` (tests/test_docs_site.py runs it).
# The pages are in docs/pages/; the reference pages that other files point at by path
# (docs/hil-protocol.md, docs/plant-interface.md, docs/variables.md, docs/architecture.md) stay
# where they are and are included into their site page, so they are written in one place.
site_name: tendon-mpc-cosim
site_description: MPC of a tendon-driven surgical tool as FMI co-simulation units, with HIL.
docs_dir: pages
site_dir: ../build/docs-site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: !relative $config_dir
      check_paths: true
validation:
  links:
    not_found: warn
    anchors: warn
nav:
  - Home: index.md
  - Tutorials:
      - First run: tutorials/first-run.md
      - Your own path: tutorials/your-own-path.md
      - HIL with a real robot: tutorials/hil-real-robot.md
      - Our FMUs in OMSimulator and fmusim: tutorials/other-importers.md
  - How-to guides:
      - Run the native controller: how-to/native-controller.md
      - FMI 3.0 and the compatibility files: how-to/fmi3-cross-check.md
      - Choose a horizon: how-to/horizons.md
      - Run a sweep: how-to/sweeps.md
      - Export an SSP archive: how-to/ssp.md
      - Retrain the torque model: how-to/torque-model.md
      - Run and read the tests: how-to/tests.md
  - Reference:
      - Command line: reference/cli.md
      - System files (TOML): reference/system-toml.md
      - Paths: reference/paths.md
      - The FMUs: reference/fmus.md
      - FMU variables: reference/variables.md
      - Plant interface: reference/plant-interface.md
      - HIL protocol: reference/hil-protocol.md
  - Explanation:
      - Architecture: explanation/architecture.md
      - Design: explanation/design.md
      - The paper's reproduction: explanation/paper-reproduction.md
      - Weight tuning and held-out paths: explanation/weight-tuning.md
      - Measurements: explanation/measurements.md
      - Known limitations: explanation/limitations.md
