# @package _global_
# The long CPU recipe: the short recipe's model trained longer (cosine learning-rate decay) with the
# semantic head too: 3000 steps, about 25-30 min on 2 quiet cores (weights/*.json record the shipped runs);
# resumable: python train.py experiment=synthetic_long resume=auto
defaults:
  - synthetic_cpu
  - override /heads: [tsdf, semseg]

trainer:
  max_steps: 3000
optim:
  scheduler:  # cosine decay to min_ratio x optim.lr over the run (atlas/model/optim.py)
    _target_: atlas.model.optim.cosine_decay
    _partial_: true
    total_steps: ${trainer.max_steps}
    min_ratio: 0.05
checkpoint_every_n_steps: 500
