# @package heads.semseg
# semantic logits (NYU40 ids, 0 = unlabelled and ignored), cross-entropy on observed surface voxels
num_classes: 41
loss_weight: 0.05
