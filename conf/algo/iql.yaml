# Independent Q-learning: each robot bootstraps on its own next value (f = identity).
defaults:
  - iql_schema
  - _self_

alpha: 0.9
gamma: 0.9
temperature: 1.0
waiting: frozen
waiting_reward: -1.0
