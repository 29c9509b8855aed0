# python data_gen/generate.py num_frames=N image_size=S seed=K out_dir=PATH  (eyels.train.dataset.generate)
defaults:
  - scene: default
  - render: default
  - _self_          # last: the scene overrides below win over scene/default.yaml

num_frames: 200
image_size: 512
seed: 0
out_dir: data/generated
num_textures: 0      # 0 = every frame shows its own procedural eye; N > 0 = a pool of N eyes
val_fraction: 0.1    # YOLO val split (train.txt / val.txt)
progress: true
overwrite: false     # true = delete the frames in out_dir first (else a different config there is refused)

# dataset scenes: vary the trocar side and the light, beyond the closed-loop defaults
scene:
  image_size: ${image_size}
  trocar_azimuth_jitter_deg: 35.0
  light_jitter_mm: 0.6

# cannula poses (eyels.train.dataset.PoseSampling)
poses:
  p_start_pose: 0.12      # keep the episode start pose (its shadow often outside the view)
  p_free_shadow: 0.12     # else the tip's shadow is required on the visible, lit retina, except this often
  tip_radius_mm: 5.2
  clearance_mm: [0.08, 5.0]
  clearance_skew: 1.4
  min_light_distance_mm: 1.5
  min_shaft_clearance_mm: 0.05
  max_tries: 200

hydra:
  job:
    chdir: false
  run:
    dir: outputs/generate/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
