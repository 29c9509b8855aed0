# python -m eyels.closed_loop — the closed-loop evaluation (eyels.closed_loop). The defaults live in the config
# dataclasses (eyels/configs.py registers them); the files here hold overrides only.
defaults:
  - _self_
  - scene: default
  - render: default
  - robot: default
  - disturb: default
  - controller: paper
  - perception: oracle
  - light_control: null
  - eval: default
  - experiment: null

out_dir: null   # default: Hydra's run folder

hydra:
  job:
    chdir: false
  run:
    dir: outputs/closed_loop/${now:%Y-%m-%d_%H-%M-%S_%f}  # (µs: two runs started in one second get two folders)
  sweep:
    dir: multirun/closed_loop/${now:%Y-%m-%d_%H-%M-%S_%f}
    subdir: ${hydra.job.num}
  callbacks:
    sweep_summary:
      _target_: eyels.sweep_summary.SweepSummaryCallback
