"""This machine's processes: whether one still lives (the job runner, the tiles and the
admission's reservations record the pid of the process that holds them, and ask when it may
be gone), and a pool process handing back the memory its last task freed."""

from __future__ import annotations

import ctypes
import ctypes.util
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


def _libc_trim():
    name = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None


_MALLOC_TRIM = _libc_trim()  # glibc's; None on other C libraries (musl, macOS)


def release_freed_memory() -> None:
    """Give the C heap's free pages back to the system (glibc's ``malloc_trim``): a task frees
    its arrays, but the heap keeps the pages of the smaller ones, so an idle pool process that
    ran a 1M-point tile held 100-140 MB more than it needed, on every pool process of a host.
    Nothing where the C library has no such call."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)
