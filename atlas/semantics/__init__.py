"""Semantic label sets shared by the data, the semantic head and the evaluation: NYU40 ids (as ScanNet uses them)
and the ScanNet-20 benchmark subset (:mod:`.labels`)."""
