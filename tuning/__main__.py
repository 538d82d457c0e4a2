"""``python -m tuning``: the same as ``jaxftc tune``."""

import sys

from .cli import main

sys.exit(main())
