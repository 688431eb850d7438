"""Whether a process of this machine still lives: the job runner, the tiles and the admission's
reservations record the pid of the process that holds them, and ask when it may be gone."""

from __future__ import annotations

import os


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (one of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
