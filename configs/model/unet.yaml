# Compact U-Net (eyels.perception.model.UNet). input_size: the frame is area-resized to this (px).
# unshuffle 2 puts the finest level at 128 px: the small target (≈ 10 px radius at 512) needs it —
# with the decoder ending at 64 px even perfect soft masks upsampled reach only IoU ≈ 0.83 on it.
name: unet
input_size: 256
channels: [12, 24, 48, 64, 96]
unshuffle: 2
enc_convs: 1
dec_convs: 1
block: conv
head: shuffle
