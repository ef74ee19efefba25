# @package heads.semseg
# semantic logits (NYU40 ids, 0 = unlabelled and ignored), cross-entropy on observed surface voxels
num_classes: 41
loss_weight: 0.05
class_balance: 0.0   # class weights n_c^-p over each batch's loss voxels (atlas/heads/semseg.py); 0 = the paper
