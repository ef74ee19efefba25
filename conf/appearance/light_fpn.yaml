# @package appearance
# a 2D backbone of the semantic head's own (appearance=light_fpn with heads.semseg.appearance={...}): its
# features' mean over the frames is read by that head only; the 3D CNN and the TSDF never see it
name: light_fpn
out_channels: 16
