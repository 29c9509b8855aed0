# @package perception
# Perception noise (eyels.perception.noisy), merged into the perception config; any non-zero value
# wraps the chosen perception in NoisyPerception (seeded from the episode rng).
noise_px: 0.0          # Gaussian std of the tip and shadow-tip keypoints (px of the actual frame)
drop_prob: 0.0         # probability a frame is dropped (cannula and shadow both missing)
shadow_drop_prob: 0.0  # probability the cannula shadow alone is missing
dir_noise_deg: 0.0     # Gaussian std of the tip / shadow direction (deg)
