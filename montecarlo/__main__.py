"""``python -m montecarlo``: the same command as ``jaxftc montecarlo``."""

import sys

from .cli import main

sys.exit(main())
