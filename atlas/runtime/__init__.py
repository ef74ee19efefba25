"""Process-level settings: CPU threads and the OpenMP wait policy (:mod:`.threads`)."""
