# @package _global_
# The CPU recipe trained on synthetic rooms and real captures together (data=mixed), the synthetic frames
# degraded as a real camera would (atlas/data/photometric.py). The real part reads prepared scenes under
# ${oc.env:ATLAS_REAL_DIR,data/real} (docs/results.md, "Real captures").
defaults:
  - synthetic_cpu
  - override /data: mixed

data:
  dataset:
    parts:
      synthetic:
        photometric: {exposure: 0.15, white_balance: 0.05, vignetting: 0.3, noise: 0.02, blur: 0.3}
