# The built-in synthetic rooms, generated under ${paths.data_dir}/synthetic on first use.
dataset:
  name: synthetic
  root: ${paths.data_dir}/synthetic
  num_scenes: 60
  val_scenes: 4
  seed: 0
  generator: {}        # options of atlas.data.synthetic (width, height, num_frames, ...)
  frame_selection: random   # training frames: random (the paper; crop was measured and removed)
  pad_below_m: [0.25, 1.5]   # grid below the lowest observed point: training draws up to 1.5 m (reconstruction grids start well below the floor), validation 0.25
  cache_mb: 1024            # GT volumes and decoded frames kept per loader process (least recently used out)
batch_size: 1
num_workers: auto   # loader processes: none on <= 2 cores while training takes both (one beside a busy process), 1 on 3-4, 2 beyond; or a count
volume_in_loader: auto   # a feature volume without weights (colour + mean) computed by the loader on CPU: auto | true | false
samples_per_epoch: 100
val_num_frames: null
