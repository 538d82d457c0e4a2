"""``python -m jaxftc``: the same as the ``jaxftc`` console script."""

import sys

from .cli import main

sys.exit(main())
