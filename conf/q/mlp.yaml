# A Q network per robot (TorchRL MultiAgentMLP over the one-hot state) trained with Adam on
# the algorithm's TD objective, bootstrapping on soft-updated target parameters (docs/neural.md).
defaults:
  - mlp_schema
  - _self_

depth: 2
num_cells: 64
activation: relu
share_params: true
lr: 0.001
batch_size: 256
buffer_size: 100000
learning_starts: 1000
updates_per_step: 1
tau: 0.01
hard_update_interval: 0  # > 0: HardUpdate every this many gradient steps, instead of tau
double_q: false
