# python -m eyels.closed_loop — the closed-loop evaluation (eyels.closed_loop).
defaults:
  - _self_
  - scene: default
  - render: default
  - controller: paper
  - perception: oracle
  - noise: none            # perception.noise_px / drop_prob / ... (eyels.perception.noisy)
  - robust: auto           # temporal gate, holds, degenerate light (eyels.control.robust)
  - light_control: "off"   # light_control=auto moves the light (eyels.light)
  - eval: default
  - optional experiment: null

out_dir: null   # default: Hydra's run folder

# the simulated RCM robot (eyels.robot.RobotConfig)
robot:
  r_min_mm: 0.5
  r_max_mm: 24.0        # the eye's diameter: every point inside is within reach
  polar_min_deg: -30.0
  polar_max_deg: 89.0
  noise_frac: 0.0       # relative std of each executed step
  backlash_r_mm: 0.0
  backlash_deg: 0.0
  latency_frames: 0

hydra:
  job:
    chdir: false
  run:
    dir: outputs/closed_loop/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/closed_loop/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  callbacks:
    sweep_summary:
      _target_: eyels.sweep_summary.SweepSummaryCallback
