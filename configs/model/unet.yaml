# Compact U-Net (eyels.perception.model.UNet). input_size: the frame is area-resized to this (px).
name: unet
input_size: 256
channels: [32, 48, 64, 96]
unshuffle: 4
enc_convs: 2
dec_convs: 1
block: conv
head: shuffle
