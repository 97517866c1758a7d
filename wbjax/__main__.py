"""``python -m wbjax``: the ``wbjax`` command line."""

import sys

from wbjax.cli import main

sys.exit(main())
