"""``python -m atlas.data.synthetic out=DIR num_scenes=N seed=S [key=value ...]`` (see :mod:`.cli`)."""

import sys

from atlas.data.synthetic.cli import main

if __name__ == "__main__":
    sys.exit(main())
