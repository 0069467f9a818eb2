# Value decomposition: Q_tot = sum_i Q_i; one team TD error moves every robot's entry.
# step=joint: entries move alpha/n * delta, so Q_tot moves alpha * delta (stable at n = 8).
defaults:
  - vdn_schema
  - _self_

alpha: 0.9
gamma: 0.9
temperature: 1.0
step: joint
waiting: frozen
waiting_reward: -1.0
