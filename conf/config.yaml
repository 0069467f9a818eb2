# Root config of `python train.py`. Every key is documented in docs/configuration.md.
defaults:
  - train_schema
  - env: moving_target
  - algo: dcm
  - _self_

robots: 8
seed: 0
num_envs: 64
total_steps: 20000
device: cpu
log_interval: 1000
progress: true
exists: overwrite

hydra:
  run:
    dir: runs/${env.name}/robots_${robots}/${algo.name}/seed_${seed}
  sweep:
    dir: runs/sweeps/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${env.name}/robots_${robots}/${algo.name}/seed_${seed}
  job:
    chdir: false
