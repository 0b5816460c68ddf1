"""``python -m lscem.cli``: the ``lscem`` command."""

import sys

from .main import main

sys.exit(main())
