# Per-robot Q tables and the exact tabular step (paper eq. 2): the default.
defaults:
  - table_schema
  - _self_
