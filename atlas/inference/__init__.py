"""Inference: a scene's frames to a TSDF volume and mesh (:mod:`.reconstruction`), the batch over scenes behind
``reconstruct.py`` and ``evaluate.py ckpt=...`` (:mod:`.run`), and ``evaluate.py`` itself, which reconstructs
with ``ckpt=`` and then scores (:mod:`.evaluate_cli`)."""
