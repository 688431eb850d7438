"""``python -m mslcore.cli``: the ``mslnet`` command."""

import sys

from mslcore.cli import main

sys.exit(main())
