"""``python -m cli ...`` is the ``rti-nmpc`` command."""

import sys

from cli.main import main

if __name__ == "__main__":  # not when re-imported by a spawned process (Dask's workers)
    sys.exit(main())
