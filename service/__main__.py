"""`python -m service`: the same as `hrm serve`."""

import sys

from .serve import main

sys.exit(main())
