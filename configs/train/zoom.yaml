# The zoom net (perception.zoom_checkpoint): the shipped segmenter fine-tuned on native-resolution crops of the
# net's input size around a cannula tip or shadow tip only (no whole frames), for the zoom pass of perception.zoom.
#   python train/seg.py train=zoom checkpoint=checkpoints/segmenter_zoom.pt
# Its validation figures during training are of whole frames (which this net is not for); its own figures come
# from the closed loop and from the zoom pass on loop frames (docs/RESULTS.md).
defaults:
  - default
  - _self_
name: zoom
init: checkpoints/segmenter.pt
steps: 3300
lr: 0.002
zoom_fraction: 1.0
