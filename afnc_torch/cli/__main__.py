"""`python -m afnc_torch.cli`: the same as the `afnc` console script."""

import sys

from . import main

sys.exit(main())
