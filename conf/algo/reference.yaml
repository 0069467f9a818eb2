# The hand-coded reference policy of the env (no learning): the chaser for the moving target,
# the BFS policy for box pushing. It logs the same curves and marks the ceiling in comparisons.
defaults:
  - reference_schema
  - _self_
