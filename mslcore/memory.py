"""Whether this machine has the memory a detection of n points needs, asked before reading it.

A cloud beyond the memory left does not fail with an exception: the kernel's OOM killer ends the
process (the command line dies with no message, a worker's job is lost). So the readers' callers
compare what the run will need with what is left first, and refuse with one line.

The need is a lower bound of measured peaks (BENCHMARKS.md, "Refused before the kernel kills
it" and "Coordinates at the precision they came in"): a cloud described whole peaks above
``WHOLE_BASE + WHOLE_PER_POINT * n`` bytes (measured: 0.6 GiB at 100k points, 1.4 GiB at 1M), a
tiled one above a whole tile's peak plus ``CLOUD_PER_POINT`` bytes for each point of the cloud
(float32 coordinates, as PLY and LAS/LAZ are held: 1.9 GiB at 10M, 2.3 GiB at 20M, 5.1 GiB at
100M, 2.5 GiB at 20M in and out of LAZ, 17.7 GiB at 300M from LAS with exact copies; float64
ones peak higher: 3.3 GiB at 20M from NPY). A
cloud with exact copies (a LAS scan rounded onto its grid holds a few) needs
``COPIES_PER_POINT`` bytes a point more, for the maps between its points and their first
copies; that is known only once it is read, so the pipeline asks again when it finds copies
(``copies=True``). Coordinates held as float64 (E57, text, meshes, float64 arrays, PLY
``double``, LAS/LAZ too wide for float32 offsets on their grid) need ``FLOAT64_PER_POINT``
bytes a point more (``float64=True``; a file's inspection says which it will be). A preview
(``DetectConfig.target_points``, or a cloud too noisy for its density, ``mslcore.noise``) of
up to PREVIEW_THIN_RATIO times its own size outlier-tests and simplifies the whole cloud:
``PREVIEW_PER_POINT`` bytes a point (``preview``: its size; measured on a 10M and a 20M-point
scan, BENCHMARKS.md "Noise that spans spacings"); a larger cloud is outlier-tested tile by tile
(whole up to a tile) and seen as a copy by cubes (``mslcore.thinning``): the larger of those two
steps' needs and ``COPY_PER_POINT`` bytes a point. What is
left is the least of the system's available memory and, in a container, its cgroup's limit
less what the cgroup holds that it cannot give back. So a refusal means the run would not fit.
"""

from __future__ import annotations

import os
from pathlib import Path

from mslcore.config import PREVIEW_THIN_RATIO
from mslcore.errors import ErrorCode, InputError

__all__ = [
    "COPIES_PER_POINT",
    "COPY_PER_POINT",
    "FLOAT64_PER_POINT",
    "PREVIEW_PER_POINT",
    "available_bytes",
    "check_memory",
    "needed_bytes",
]

WHOLE_BASE = 400 * 2**20  # bytes: interpreter, torch and the model, and the fixed buffers
WHOLE_PER_POINT = 900  # bytes a point of a cloud described whole
CLOUD_PER_POINT = 40  # bytes a point of a tiled cloud beyond its tiles' working set (the
#: fewest measured at scale: 100M float32 points, 5,246 MiB)
COPIES_PER_POINT = 8  # bytes a point of a cloud with exact copies: two int32 maps (duplicates)
#: bytes a point more when the coordinates are float64: the cloud's 12 (measured: 10M points
#: as float64 NPY peak 127 MiB above the same points as float32 NPY)
FLOAT64_PER_POINT = 12
#: bytes a point of a cloud outlier-tested and simplified whole for a preview, before its kept
#: points are described (measured: a float32 scan thinned 256 times, 2,568-2,640 MiB at 10M
#: points, 4,592 MiB at 20M; 2,322 MiB at 10M for a preview of 1.5M points)
PREVIEW_PER_POINT = 200
#: bytes a point of a cloud seen as a preview of a copy by cubes (``mslcore.thinning``), beyond
#: its tiles' outlier tests and the copy's preview: the cloud, its plan, its answers and
#: transients that grow with it (the most under every measured peak: 19 a point between noisy
#: scans of 10M and 20M points, 63 between 20M and 100M)
COPY_PER_POINT = 36

_CGROUP = Path("/sys/fs/cgroup")
#: (limit, usage, statistics) files of cgroup v2, then v1
_CGROUP_FILES = (
    ("memory.max", "memory.current", "memory.stat"),
    ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes", "memory/memory.stat"),
)
_RECLAIMABLE = ("inactive_file", "total_inactive_file")  # page cache the cgroup gives back


def needed_bytes(
    n_points: int,
    tile_points: int,
    *,
    copies: bool = False,
    float64: bool = False,
    preview: int | None = None,
) -> int:
    """A lower bound of the peak memory of detecting ``n_points`` points in tiles of at most
    ``tile_points`` (bytes, the process' baseline included); ``copies``: some of the points
    are exact copies of others; ``float64``: the coordinates are held as float64; ``preview``:
    the cloud is seen as a preview of that many points (described as a cloud of that size is),
    its simplification (of the cloud or of a copy by cubes) before them."""
    maps = COPIES_PER_POINT * n_points if copies else 0
    wide = FLOAT64_PER_POINT * n_points if float64 else 0
    return WHOLE_BASE + _working_bytes(n_points, tile_points, preview) + maps + wide


def _working_bytes(n: int, tile_points: int, preview: int | None) -> int:
    """``needed_bytes`` less the baseline, the copies' maps and float64's share."""
    if preview is None or n <= preview:  # every point where it lies
        return WHOLE_PER_POINT * min(n, tile_points) + (
            CLOUD_PER_POINT * n if n > tile_points else 0
        )
    seen = _working_bytes(preview, tile_points, None)  # its kept points, whole or in tiles
    if n <= PREVIEW_THIN_RATIO * preview:  # the whole cloud outlier-tested and simplified first
        return max(PREVIEW_PER_POINT * n, seen)
    # its outliers tested whole or tile by tile, then the copy's preview, beside its answers
    tested = PREVIEW_PER_POINT * n if n <= tile_points else WHOLE_PER_POINT * tile_points
    copy = max(PREVIEW_PER_POINT * PREVIEW_THIN_RATIO * preview, seen)
    return max(tested, copy) + COPY_PER_POINT * n


def available_bytes() -> int | None:
    """Memory this process may still take, in bytes; None where the system does not say
    (not Linux)."""
    found = [_meminfo_available(), _cgroup_room()]
    known = [value for value in found if value is not None]
    return min(known) if known else None


def check_memory(
    n_points: int,
    tile_points: int,
    *,
    resident: int | None = None,
    copies: bool = False,
    float64: bool = False,
    preview: int | None = None,
    what: str | None = None,
    instead: str = "free memory, run it on a larger machine, or split the scan",
) -> None:
    """Raise ``InputError`` "too_large" when detecting ``n_points`` points would need more memory
    than is left: ``needed_bytes`` less what the process holds already (``resident`` bytes,
    default its resident set), against ``available_bytes``. ``what``: how the message names
    the points (default "<n_points> points"); ``instead``: what the message tells to do."""
    available = available_bytes()
    if available is None:
        return
    held = _resident_bytes() if resident is None else resident
    more = needed_bytes(n_points, tile_points, copies=copies, float64=float64, preview=preview)
    more -= held
    if more > available:
        told = ["float64"] if float64 else []
        told += ["some of them exact copies"] if copies else []
        some = f" ({', '.join(told)})" if told else ""
        raise InputError(
            f"{what or f'{n_points} points'}{some} need about {more / 2**30:.1f} GiB more memory than this "
            f"process holds, and {available / 2**30:.1f} GiB is left: {instead}",
            ErrorCode.TOO_LARGE,
        )


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_room() -> int | None:
    """The cgroup's limit less its usage that it cannot reclaim; None without a limit."""
    for limit_name, usage_name, stat_name in _CGROUP_FILES:
        try:
            limit = (_CGROUP / limit_name).read_text().strip()
            usage = int((_CGROUP / usage_name).read_text())
        except (OSError, ValueError):
            continue
        if limit == "max" or not limit.isdigit() or int(limit) >= 2**60:
            return None  # no limit (v1 reads a huge number)
        reclaimable = 0
        try:
            for line in (_CGROUP / stat_name).read_text().splitlines():
                name, _, value = line.partition(" ")
                if name in _RECLAIMABLE:
                    reclaimable = max(reclaimable, int(value))
        except (OSError, ValueError):
            pass
        return max(int(limit) - (usage - reclaimable), 0)
    return None


def _resident_bytes() -> int:
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0
