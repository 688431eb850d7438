"""``python -m worker.healthcheck``: exit 0 when a worker on this host has sent a fresh heartbeat.

The container healthcheck of the worker service (docker-compose.yml); the API's is ``/healthz``.
"""

from __future__ import annotations

import socket
import sys

from worker.settings import get_settings
from worker.storage import open_storage


def main() -> int:
    settings = get_settings()
    host = socket.gethostname()
    alive = [
        w
        for w in open_storage(settings).live_workers(3 * settings.heartbeat_interval + 1)
        if w.get("host") == host
    ]
    print(f"{len(alive)} live worker(s) on {host}")
    return 0 if alive else 1


if __name__ == "__main__":
    sys.exit(main())
