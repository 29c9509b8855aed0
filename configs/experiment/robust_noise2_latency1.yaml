# @package _global_
# The robustness figure: servo on the benchmark targets with 2 px Gaussian keypoint noise (px of the 512 px frame)
# and 1 frame of robot latency; servo measures both itself (the tip's projective model, its latency waits).
defaults:
  - override /eval: benchmark
  - override /perception: oracle
  - override /controller: servo
perception:
  noise_px: 2.0  # the keypoint noise
robot:
  latency_frames: 1  # the robot's latency
controller:
  robust:
    temporal: null  # no keypoint filter: the servo measures the noise itself
