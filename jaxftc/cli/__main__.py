"""``python -m jaxftc.cli``: the same as the ``jaxftc`` console script."""

import sys

from . import main

sys.exit(main())
