"""``python -m bridge fly ...`` / ``python -m bridge plant ...``."""

import sys

from .cli import main

sys.exit(main())
