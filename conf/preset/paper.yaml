# @package _global_
# The paper's settings, literally: alpha = gamma = 0.9, Boltzmann selection at a fixed T = 1.
# Select with `preset=paper` (it replaces the env/algo-specific preset chosen by default).
algo:
  alpha: 0.9
  gamma: 0.9
  exploration: boltzmann
  temperature: 1.0
  temperature_final: null
  anneal_steps: 0
  alpha_final: null  # a constant step size
  alpha_anneal_steps: 0
  alpha_anneal_start: 0
