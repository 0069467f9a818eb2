# @package _global_
# hysteretic on box pushing: the exploration chosen by measurement for DCM (docs/results.md),
# so that comparisons differ only in the algorithm. `preset=paper` gives the paper's settings.
algo:
  alpha: 0.1
  beta: 0.01
  exploration: epsilon_greedy
  epsilon: 1.0
  epsilon_final: 0.05
  anneal_steps: 20000
