site_name: femflow
site_description: Variational fluid motion estimation (PIV, PTV) with finite elements
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_signature_annotations: false
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
nav:
  - Home: index.md
  - User guide:
      - Install and first steps: guide.md
      - Conventions, units, files: conventions.md
      - Batch processing and clusters: batch.md
  - Methods:
      - Robust estimates and the confidence map: robustness.md
      - Horn–Schunck: horn_schunck.md
      - Cross-correlation: correlation.md
      - Div-curl and second order: turbulence.md
      - Optical Stokes Flow: stokes.md
      - Vorticity transport (sequences): vorticity.md
      - Particle tracking: ptv.md
      - FEM core: fem.md
      - Speed and memory: speed.md
  - Studies:
      - PTV 2-D: ptv_2d.md
      - PTV 3-D: ptv_3d.md
      - PTV on detected particles: ptv_detected.md
      - PTV at large displacements: ptv_large_displacement.md
      - PTV on DNS turbulence particles: ptv_dns.md
      - PTV benchmark: bench_ptv.md
      - Vorticity transport, 64² sequence: vorticity_results.md
      - Vorticity transport, 128² sequence: vorticity_results_128.md
      - Vorticity transport benchmark: vorticity_benchmark.md
  - API reference: api.md
