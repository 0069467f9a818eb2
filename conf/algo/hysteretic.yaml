# Hysteretic independent learners (Matignon et al. 2007, the paper's reference [11]):
# rate alpha for positive TD errors, the smaller beta for negative ones.
defaults:
  - hysteretic_schema
  - _self_

alpha: 0.9
beta: 0.1
gamma: 0.9
temperature: 1.0
waiting: frozen
waiting_reward: -1.0
