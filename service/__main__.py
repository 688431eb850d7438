"""``python -m service``: the same as ``mslnet serve``."""

import sys

from service.commands import main

sys.exit(main())
