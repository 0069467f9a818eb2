# @package _global_
# DCM on the moving target: settings chosen by measurement (docs/greedy_study.md, issue 13).
# Step size 0.9 -> 0.1 and temperature 1 -> 0.1, both geometric over the whole run: with the
# paper's constant alpha = 0.9 each entry is roughly its last target, and DCM's 1/n mix makes
# entries written in different situations contradict each other, so the saved table played
# greedily can loop (8 robots: 3 of 10 held-out seeds at 38-51 % of the chaser). With the
# decay every held-out seed is >= 95 % at 4 and 8 robots; 2 robots stays at 94.7-96 % with any
# setting (IQL too). `preset=paper` restores the paper's literal settings.
algo:
  alpha_final: 0.1
  alpha_anneal_steps: ${total_steps}
  temperature_final: 0.1
  anneal_steps: ${total_steps}
