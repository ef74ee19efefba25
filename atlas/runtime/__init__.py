"""How the package runs: CPU threads and the OpenMP wait policy (:mod:`.threads`), precision (:mod:`.precision`),
atomic file output (:mod:`.io`) and the command line of every tool (:mod:`.cli`)."""
