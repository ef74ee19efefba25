# small CNN for the 2-core CPU recipe, 32 channels at stride 4
name: light_fpn
out_channels: 32
