# Reference policy of the moving target (no learning): each robot steps to reduce its distance.
defaults:
  - chaser_schema
  - _self_
