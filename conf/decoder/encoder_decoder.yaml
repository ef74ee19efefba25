# SPEC §5: channels at 1x, 2x, 4x, 8x the finest voxel; residual blocks per scale
name: encoder_decoder
channels: [32, 64, 128, 256]
encoder_blocks: [1, 2, 3, 4]
decoder_blocks: [3, 2, 1]
norm: bn           # bn (the paper; synced under DDP), gn (GroupNorm: independent of the batch size) or none
channels_last: false  # true: channels-last weights and activations, faster under bf16 but rounded differently (docs/performance.md)
