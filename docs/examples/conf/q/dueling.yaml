# q=dueling (docs/examples/dueling_network.py): found through hydra.searchpath.
defaults:
  - dueling_schema
  - _self_

hidden: 64
lr: 0.001
