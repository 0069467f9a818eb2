# DCM-MultiQ (paper eq. 2): y_i = R_i + gamma * sum_j f(i,j) V_j(s'_j), f uniform 1/n.
defaults:
  - dcm_schema
  - _self_

alpha: 0.9
gamma: 0.9
temperature: 1.0
correlation: uniform
self_weight: 0.5
radius: 2.0
beta: null
waiting: frozen
waiting_reward: -1.0
