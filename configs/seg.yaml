# python train/seg.py [mode=train|eval] — segmenter training / evaluation (eyels.train.seg_train).
defaults:
  - _self_                        # first, so that train=smoke (a _global_ file) can override data / val
  - model: unet
  - train: default
  - scene: default
  - optional render: default

mode: train                       # train | eval
checkpoint: checkpoints/segmenter.pt   # train: written here (+ .md model card); eval: read from here
out_dir: null                     # where log.csv / last.pt / metrics.json go (null: the Hydra run folder)
seed: 0                           # weights init and batch order
threads: 2                        # torch.set_num_threads (the machine has 2 cores)
backend: torch                    # eval: torch | onnx
zoom_checkpoint: null             # eval: with a zoom net (train=zoom), every figure is of the zoom pass of
                                  # perception.zoom: the windows around the tips found relabelled by this net
update_card: false                # eval: rewrite the checkpoint's model card with the figures measured here
refine:                           # edge-aware refinement of the upsampled class probabilities against the frame's edges
  mode: guided                    # (a guided filter, eyels.perception.refine): none | guided. Used by every evaluation
  radius_px: 8.0                  # here (training-time validation, the card, mode=eval); seed 777: target IoU
  eps: 1.0e-4                     # 0.866 -> 0.900, mAP50-95 0.830 -> 0.901 (docs/RESULTS.md). Window radius px at 1024
  target_guide: grey              # the target plane's guide: value | grey (the others: value channel)
features: {}                      # eval: overrides of the mask → tip extraction (eyels.perception.features.FeatureConfig),
                                  # e.g. +features.rim_stubs=true +features.min_partial_arc_deg=45 (as perception=learned)

data:                             # train: the training frames; eval: the frames evaluated
  source: render                  # render | synthetic (toy frames for tests)
  seed: 1
  num_frames: 2400
  cache_dir: data/seg             # rendered frames are cached here (.npz); null = no cache
  frames_per_texture: 20          # frames sharing one procedural fundus texture
  ray_fraction: 0.0               # poses near the light ray through the target (the servo's final approach);
                                  # 0.35 was tried: better shadow-tip p95 there, worse medians and retinal loop
  loop_fraction: 0.4              # the last this fraction of the frames: scenes recorded from oracle closed-loop
                                  # approaches (paper; servo with the light moved), eyels.train.loop_frames.
                                  # v4 (shipped): paper x learned 200: 14 -> 24 successes, 0 contacts (RESULTS).
                                  # mode=eval: 0 = the random-pose frames of the earlier tables, 1 = loop frames only
  rim_fraction: 0.0               # of the random-pose frames: poses with the cannula's shadow tip on the field-of-view
                                  # rim (eyels.train.seg_data.sample_rim_pose), its cap cut by the rim
  loop_runs: null                 # the closed-loop runs recorded, each a list of overrides (null: the paper's and the
                                  # servo's, oracle perception). A run with perception=learned records where that net's
                                  # own errors take the loop (one DAgger round); its checkpoint's digest keys the cache
  synthetic_size: 128
val:                              # held-out frames (another seed), evaluated during and after training
  seed: 90001
  num_frames: 64

hydra:
  run:
    dir: outputs/seg/${mode}-${train.name}
  job:
    chdir: false
