# Root config of `python train.py`. Every key is documented in docs/configuration.md.
defaults:
  - train_schema
  - _self_
  # The env's task family (conf/task/): every env config names its own, and a map of the box
  # task (shipped or yours: `defaults: [box_pushing, _self_]`) inherits `box_pushing`.
  - task: none
  - env: moving_target
  - algo: dcm
  - q: table                                # the Q function: table (the paper's) or mlp
  # Run settings of the task family (box pushing: 2 robots), conf/env_defaults/<task>.yaml.
  - optional env_defaults: ${task}
  # Tuned settings for a (task family, algo) pair when conf/preset/<task>_<algo>.yaml exists;
  # `preset=paper` selects the paper's literal settings instead, `~preset` none.
  - optional preset: ${task}_${algo}
  - override hydra/help: train               # `python train.py --help`: conf/hydra/help/train.yaml

robots: 8
seed: 0
num_envs: 16
runs: 1
log_runs: separate
total_steps: 20000
device: cpu
compile: false
native: false
log_interval: 500
eval_interval: 2000
eval_steps: 1000
eval_envs: 16
eval_sample: true
eval_render: false
progress: true
exists: overwrite
grid: {}                                    # grid.algo.alpha=[0.1,0.5]: a sweep as one batched run

# Run layout: runs/<env config>/robots_<n>/<algo>/[<other overrides>/]seed_<k>/, so that
# `tensorboard --logdir runs` overlays runs and variants (e.g. algo.waiting=learn) never collide.
# The last level (dcm_run_leaf) is seed_<k>, or aggregate_seeds_<k>-<k+R-1> for
# runs=R log_runs=aggregate: an aggregate never writes over a seed's own run.
# `resume=<run dir>` runs in that directory (dcm_resume_or), with the config of its checkpoint.
# Hydra's record of the composition (.hydra/) is written by train.py, not by Hydra, so that a
# command refused before it trains (exists=error, a locked or resumed directory) leaves the
# record of the run there untouched.
hydra:
  output_subdir: null
  run:
    dir: ${dcm_resume_or:${resume},'runs/${hydra:runtime.choices.env}/robots_${robots}/${algo.name}/${hydra.job.override_dirname}/${dcm_run_leaf:${seed},${runs},${log_runs}}'}
  sweep:
    dir: runs/sweeps/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:runtime.choices.env}/robots_${robots}/${algo.name}/${hydra.job.override_dirname}/${dcm_run_leaf:${seed},${runs},${log_runs}}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [env, robots, algo, seed, runs, log_runs, progress, exists, compile, native, resume, checkpoint_interval, checkpoint_keep]
