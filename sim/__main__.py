"""``python -m sim ...`` is the same as the ``rti-nmpc`` command."""

import sys

from .cli import main

if __name__ == "__main__":  # not when re-imported by a spawned process (Dask's workers)
    sys.exit(main())
