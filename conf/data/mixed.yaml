# Synthetic rooms and real captures in one run (atlas/data/mixed.py): each training sample is drawn from a
# part with probability weight / sum of weights; validation is every part's own validation set.
# The real part reads prepared scenes (ScanNet export layout with gt/ at the recipe's voxel sizes):
#   python -m atlas.data.check scene=DIR; python -m atlas.data.prepare DIR voxel_sizes_m=0.08,0.16,0.32
dataset:
  name: mixed
  parts:
    synthetic:
      name: synthetic
      root: ${paths.data_dir}/synthetic
      num_scenes: 60
      val_scenes: 4
      seed: 0
      generator: {}
      weight: 0.5
    real:
      name: scenes
      root: ${oc.env:ATLAS_REAL_DIR,${paths.data_dir}/real}
      scenes: null        # null: every prepared scene under root
      weight: 0.5
      val: {}             # overrides for the validation split, e.g. {scenes: [held_out_scene]}
  frame_selection: random
  pad_below_m: [0.25, 1.5]
  cache_mb: 1024
batch_size: 1
num_workers: auto
volume_in_loader: auto
samples_per_epoch: 100
val_num_frames: null
