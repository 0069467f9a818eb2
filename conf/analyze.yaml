# Root config of `python scripts/analyze.py` (docs/theory.md): the linearised update of one
# learner (the `algo` group, shared with train.py), or of every learner with sweep=true.
defaults:
  - analyze_schema
  - algo: dcm
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

robots: 8
samples: 1000  # random layouts for a dynamic correlation (algo.correlation=neighbors)
grid_size: 10  # the layouts' grid side
seed: 0  # seeds the layouts and the random row-stochastic matrices
matrix: null  # a custom correlation f for algo=dcm, e.g. 'matrix=[[0.5,0.5],[0.2,0.8]]'
sweep: false  # true: every algorithm and correlation, the figures of docs/theory.md
empirical_steps: 500  # steps of the real update on a self-loop (0: skip the check)
out: null  # output directory; null: runs/analysis/robots_<n>/<algorithm>_alpha<a>_gamma<g>

# Nothing of Hydra's own on disk: no outputs/ directory, no .hydra/, no log file.
hydra:
  output_subdir: null
  run:
    dir: .
  job:
    chdir: false
