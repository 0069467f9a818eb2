# @package _global_
# DCM on box pushing: defaults chosen by measurement (docs/results.md#box-pushing). The paper's
# settings (`preset=paper`) lock into a push-phase loop and finish no task.
algo:
  correlation: self  # own weight 0.75, the other robots share 0.25 (the paper's future work)
  self_weight: 0.75
  alpha: 0.1
  beta: 0.01
  exploration: epsilon_greedy
  epsilon: 1.0
  epsilon_final: 0.05
  anneal_steps: 20000
