"""``python -m identification``: ``jaxftc identify``."""

import sys

from identification.cli import main

sys.exit(main())
