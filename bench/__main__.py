"""``python -m lscem.bench``: the same options as ``lscem bench``."""

import sys

from lscem.cli.bench import main

if __name__ == "__main__":
    sys.exit(main())
