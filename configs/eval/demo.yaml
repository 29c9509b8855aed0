# make demo's targets: 8 random targets of seed 7, not the benchmark set.
defaults:
  - default
  - _self_
num_targets: 8
seed: 7
n_jobs: 2
max_steps: 600    # a demo, not the benchmark: a stalled episode is called stuck after 600 moves
resume: false     # make demo always runs its episodes
