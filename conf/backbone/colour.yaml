# no learned 2D weights: the normalised image itself (3 channels at stride 1, as fine as the pixels);
# with accumulator=ray_cue the 3D CNN sees the photo-consistency of each voxel. The CPU recipe's default.
name: colour
