# no learned 2D weights: soft census bits of the grey image at full resolution (atlas/backbones/census.py):
# tanh((I(p + o) - I(p)) / softness) for the neighbours o on a ring of `radius` pixels. A frame's exposure or
# white balance keeps every clear bit, so accumulator=ray_cue's variance compares local structure, not colour.
name: census
radius: 2          # pixels to the neighbours
points: 8          # 4 (axis) or 8 (axis and diagonal) neighbours
softness: 0.01     # grey-level difference at which a bit reaches tanh(1) (2.5 levels of 8 bits; docs/results.md)
colour: false      # true: append the normalised image (3 more channels)
