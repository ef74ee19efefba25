# Prepared scenes in ScanNet's export layout with gt/ volumes (one folder per scene under root).
dataset:
  name: scenes
  root: ???
  scenes: null
  pad_below_m: [0.25, 1.5]   # grid below the lowest observed point: training draws up to 1.5 m (reconstruction grids start well below the floor), validation 0.25
  cache_mb: 1024     # GT volumes and decoded frames kept per loader process (least recently used out)
batch_size: 1
num_workers: auto   # loader processes: none on <= 2 cores while training takes both (one beside a busy process), 1 on 3-4, 2 beyond; or a count
volume_in_loader: auto   # a feature volume without weights (colour + mean) computed by the loader on CPU: auto | true | false
samples_per_epoch: null
val_num_frames: null
