# @package _global_
# The issue-5 robustness number: servo on the benchmark targets with 2 px Gaussian keypoint noise
# (tip and shadow tip, px of the 512 px frame) and 1 frame of robot latency. The light probe is moved
# on a degenerate light (light_control=auto); the robust wrapper's temporal filter is off, so servo
# measures the noise itself (eyels.control.servo: tip projective model, settle frames, latency waits).
defaults:
  - override /eval: benchmark
  - override /perception: oracle
  - override /controller: servo
  - override /light_control: auto
perception:
  noise_px: 2.0
robot:
  latency_frames: 1
controller:
  robust:
    temporal:
      enabled: false
