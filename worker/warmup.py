"""Compile the detection kernels before the first job: detections on a small generated cloud.

numba compiles each kernel on its first call (68-165 s for all of them on two busy cores;
loading them from numba's on-disk cache takes a few seconds). A worker process runs ``warm_up`` before
it takes jobs, so no user's job pays for it, and ``/readyz`` answers not-ready until one has.
``python -m worker.warmup`` does the same once, e.g. while a container image is built, so the
cache ships in the image.
"""

from __future__ import annotations

import sys
import time

import numpy as np

#: points of the warm-up cloud, the preview target and the tile size below it: large enough that
#: every stage runs (the preview's simplification; a whole cloud's, with the Morton order's check
#: of crowded cells above ``mslcore.morton.CROWDED_CELL`` points; and the tiles, their survey and
#: halo check of large clouds), small enough that the detections take a second or two once
#: compiled.
WARM_UP_POINTS = 5000
WARM_UP_TARGET = 2000
WARM_UP_TILE = 1000


def warm_up_cloud(n: int = WARM_UP_POINTS, seed: int = 0) -> np.ndarray:
    """(n, 3) points on the surface of a 2 x 1 x 0.5 box: flat faces and sharp edges."""
    rng = np.random.default_rng(seed)
    half = np.array([1.0, 0.5, 0.25])
    points = rng.uniform(-1.0, 1.0, (n, 3)) * half
    axis = rng.integers(0, 3, n)
    points[np.arange(n), axis] = rng.choice([-1.0, 1.0], n) * half[axis]
    return points


def warm_up(model_path: str | None = None, device: str = "cpu") -> float:
    """Run the warm-up detections (a preview, one whole with its curves traced, and one in
    tiles) with the worker's model and device; returns the seconds they took.

    model_path : the checkpoint jobs use (``MSLNET_MODEL_PATH``), None for the shipped one.
    device : the torch device jobs use (``MSLNET_DEVICE``).

    Raises whatever the detection raises (a missing model, a broken install), so the caller can
    report it.
    """
    from mslcore.config import DetectConfig
    from mslcore.curves import trace_curves
    from mslcore.pipeline import detect

    start = time.perf_counter()
    cloud = warm_up_cloud()
    config = DetectConfig(device=device, model_path=model_path)
    detect(cloud, config=config.with_(target_points=WARM_UP_TARGET))
    trace_curves(cloud, detect(cloud, config=config))  # a job of curves=true traces them
    detect(cloud, config=config.with_(tile_points=WARM_UP_TILE))
    return time.perf_counter() - start


def model_problem(model_path: str | None, device: str) -> str:
    """Why jobs could not load the model ``model_path`` on ``device`` ("" when they can): the
    device, then the checkpoint (``mslcore.model.read_checkpoint``: missing, not a checkpoint,
    another feature version), as one line naming the variable to fix."""
    import torch

    from mslcore.model import read_checkpoint

    try:
        torch.device(device)
    except RuntimeError as exc:
        return f"MSLNET_DEVICE={device!r} is not valid: {str(exc).splitlines()[0]}"
    if device.startswith("cuda") and not torch.cuda.is_available():
        return f"MSLNET_DEVICE={device!r} is not valid: no CUDA device is available; use cpu"
    try:
        read_checkpoint(model_path)
    except (OSError, ValueError) as exc:
        what = f"MSLNET_MODEL_PATH={model_path!r}" if model_path else "the shipped model"
        return f"{what} cannot be loaded: {exc}"
    return ""


def model_refusal(model_path: str | None, device: str) -> str:
    """``model_problem`` asked in a fresh (spawned) process, so that the caller, a worker's
    main process that forks its pool or ``mslnet serve``, never holds torch: a worker whose
    model cannot load refuses to start, where it stayed up, said ready and failed every job
    ``internal``. Asked of what a deployment chose (``MSLNET_MODEL_PATH``, a device other than
    the CPU); the shipped model on the CPU is what every install is built and tested with (the
    image's build loads it, ``python -m worker.warmup``), and asking costs a start 2-3 s."""
    if model_path is None and device == "cpu":
        return ""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(model_problem, model_path, device).result()


def main() -> int:
    """``python -m worker.warmup``: warm up with the settings of the environment."""
    from worker.settings import get_settings

    settings = get_settings()
    seconds = warm_up(settings.model_path, settings.device)
    print(f"mslnet: detection kernels ready in {seconds:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
