# no learned 2D weights: zero-mean, unit-norm grey patches at full resolution (atlas/backbones/ncc.py). Their
# variance over the frames is the multi-view NCC cost of plane-sweep stereo, unchanged by a frame's gain and offset.
name: ncc
size: 3            # samples per side of the patch
step: 2            # pixels between samples (a 5 x 5 pixel footprint)
eps: 0.002         # grey-level spread per sample below which a patch reads as flat
