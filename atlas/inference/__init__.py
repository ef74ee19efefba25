"""Inference: a scene's frames to a TSDF volume and mesh (:mod:`.reconstruction`), and the batch over scenes behind
``reconstruct.py`` and ``evaluate.py ckpt=...`` (:mod:`.run`)."""
