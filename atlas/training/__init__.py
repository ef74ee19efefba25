"""Training: the seeded, resumable training run behind ``train.py`` (:mod:`.run`) and the demo (:mod:`.demo`)."""
