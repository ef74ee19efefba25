# @package heads.semseg
# semantic logits (NYU40 ids, 0 = unlabelled and ignored), cross-entropy on observed surface voxels
num_classes: 41
# weight 0.25 with every class present weighing alike: on the census recipe over 3 seeds mIoU 0.057 +- 0.006
# (NYU40) / 0.100 +- 0.006 (ScanNet-20) against 0.049 +- 0.006 / 0.087 +- 0.009 (meshed everywhere) for 0.05 with
# balance 0.5, synthetic F level (docs/results.md "Semantics"). The paper's release: loss_weight 0.05, class_balance 0
loss_weight: 0.25
class_balance: 1.0   # class weights n_c^-p over each batch's loss voxels (atlas/heads/semseg.py); 0 = the paper
