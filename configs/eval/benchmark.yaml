# The 1926-target benchmark set (eyels.scene.benchmark_scenes): scene k from episode_rng(1926, k).
defaults:
  - default
  - _self_
num_targets: 1926
seed: 1926            # BENCHMARK_SEED: fixed, so every result compares
benchmark: true
n_jobs: 2
chunk_size: 24
