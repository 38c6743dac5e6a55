"""``python -m sim ...`` is the same as the ``rti-nmpc`` command."""

import sys

from .cli import main

sys.exit(main())
