# python prepare_data.py dataset=scannet path=RAW out=PREPARED [scenes=[a,b]] [frame_stride=k]
# python prepare_data.py dataset=colmap|transforms|arkit path=SOURCE out=SCENE_DIR [fix=[gravity,scale]]
dataset: ???            # a registered dataset with a from_raw importer: scannet, colmap, transforms, arkit, <plugins>
path: ???               # scannet: the raw root (scans/, scans_test/, split files); others: the capture
out: ???                # scannet: the prepared root; others: the scene folder to write
scenes: null            # scannet: only these scene ids
frame_stride: 1         # scannet: keep every k-th frame
image_size: [640, 480]  # scannet: colour frames are resized to this (intrinsics follow)
voxel_sizes_m: [0.04, 0.08, 0.16]   # scannet: ground-truth TSDF scales (SPEC §4)
num_workers: 2          # scannet: scenes prepared in parallel (processes)
label_tsv: null         # scannet: scannetv2-labels.combined.tsv (default: found next to the raw data)
images: null            # colmap: the image folder (default: PATH/images)
undistort: true         # colmap: resample images of distorted cameras to pinhole (false: refuse them)
overwrite: false
check: true             # imports: run the pose-convention checker afterwards and print its report
fix: null               # imports: fixes to apply after the check, e.g. [gravity,scale] or all
defaults:
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: .                # nothing is written there (no .hydra/, logs to stdout); `out` is made by the importer
  output_subdir: null
  job:
    chdir: false
