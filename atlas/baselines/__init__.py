"""Classical baselines evaluated next to Atlas through the same evaluator.

* :mod:`atlas.baselines.gt_fusion` -- TSDF fusion of the true depth (an upper bound).
* :mod:`atlas.baselines.mvs` -- plane-sweep multi-view stereo (NCC or census
  cost over neighbouring frames) followed by TSDF fusion.

Both return an :class:`atlas.geometry.prediction.Prediction` on a given
voxel grid and can write it in the layout ``reconstruct.py`` uses
(``<scene>.npz`` + ``<scene>.ply``), so ``evaluate.py`` scores them like any
reconstruction.
"""
