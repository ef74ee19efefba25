# @package heads.normals
# surface normals per scale: unit vectors, trained against the normalised gradient of the GT TSDF
loss_weight: 0.1      # factor on every scale's (1 - cosine) loss
color_mesh: false     # true: colour the mesh by its normals ((n + 1) / 2 as RGB)
