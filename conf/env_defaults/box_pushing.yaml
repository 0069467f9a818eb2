# @package _global_
# Run settings that come with the box task whatever the algorithm: the paper's team of two
# robots, and long enough for the default exploration schedule (docs/results.md#box-pushing).
robots: 2
total_steps: 30000
