"""`python -m service`: the same as `hrm serve`."""

import sys

from .serve import main

if __name__ == "__main__":  # a spawned child (the Rerun logger) imports this as __mp_main__
    sys.exit(main())
