"""``python -m worker``: the same as ``mslnet worker``."""

import sys

from worker.commands import main

sys.exit(main())
