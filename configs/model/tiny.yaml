# A very small U-Net for smoke runs and tests.
name: unet
input_size: 64
channels: [8, 16]
unshuffle: 2
enc_convs: 1
dec_convs: 1
block: conv
