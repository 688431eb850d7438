"""The generated data sets: shape seeds for training, validation and the BENCHMARKS.md test
sets, and crash-safe generation of labeled clouds from them.

A shape (``mslcore.training.shapes``) is sampled (``mslcore.training.sampling``) and labeled by
the ground-truth rule (``mslcore.training.labels``); coordinates are normalised so that the
bounding-box diagonal is 1. manifold3d can crash the process on degenerate input, so
``make_cloud`` and ``generate_clouds`` build every shape in a child process and retry a crashed
seed with a derived shape variant.

This module is the generator's public face: it also answers the names of those three modules
that callers use (``make_mesh``, ``sample_cloud``, ``sharp_labels`` ...).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import sys
import warnings
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from mslcore.training.labels import LabeledCloud, mesh_sharp_segments, sharp_labels
from mslcore.training.sampling import SAMPLINGS, sample_cloud
from mslcore.training.shapes import ShapeError, make_mesh

TRAINING_SEEDS = range(0, 900_000)
VALIDATION_SEEDS = range(900_000, 1_000_000)

TEST_SETS: dict[str, dict] = {
    # The noisy sets are the clean set plus noise: same shapes, same clean samples, same labels.
    "clean": {
        "seeds": range(1_000_000, 1_000_100),
        "n_points": 20_000,
        "sampling": "uniform",
        "noise": 0.0,
    },
    "noise012": {
        "seeds": range(1_000_000, 1_000_100),
        "n_points": 20_000,
        "sampling": "uniform",
        "noise": 0.0012,
    },
    "noise020": {
        "seeds": range(1_000_000, 1_000_100),
        "n_points": 20_000,
        "sampling": "uniform",
        "noise": 0.002,
    },
    "noise030": {
        "seeds": range(1_000_000, 1_000_100),
        "n_points": 20_000,
        "sampling": "uniform",
        "noise": 0.003,
    },
    "sparse": {
        "seeds": range(1_100_000, 1_100_100),
        "n_points": (5_000, 10_000),
        "sampling": "uniform",
        "noise": 0.0,
    },
    "nonuniform": {
        "seeds": range(1_200_000, 1_200_100),
        "n_points": 20_000,
        "sampling": "nonuniform",
        "noise": 0.0,
    },
    # a simulated scan (mslcore.training.scan.ScanOptions defaults): its noise is the sensor's
    # range noise
    "scan": {
        "seeds": range(1_300_000, 1_300_100),
        "n_points": 20_000,
        "sampling": "scan",
        "noise": 0.0,
    },
}
"""The generated BENCHMARKS.md test sets; ``n_points`` as a pair is drawn per shape in that range."""


def _resolve_n(n_points, seed: int) -> int:
    if isinstance(n_points, (tuple, list)):
        low, high = (int(v) for v in n_points)
        return int(np.random.default_rng([int(seed), 3]).integers(low, high + 1))
    return int(n_points)


def _cloud_name(seed: int, variant: int, sampling: str, noise: float) -> str:
    tag = f"{seed:06d}" + (f"r{variant}" if variant else "")
    return f"shape-{tag}-{sampling}-n{noise:g}"


def _cloud_job(
    seed: int, variant: int, n_points, sampling: str, noise: float, fault_hook
) -> LabeledCloud:
    """Child-process unit of work: one shape, one cloud."""
    if fault_hook is not None:
        fault_hook(seed, variant)
    mesh, segments = make_mesh(seed, variant=variant)
    n = _resolve_n(n_points, seed)
    return sample_cloud(
        mesh,
        segments,
        n,
        sampling=sampling,
        noise=noise,
        seed=seed,
        name=_cloud_name(seed, variant, sampling, noise),
    )


def _context():
    if sys.platform.startswith("linux") and "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(
            [
                "numpy",
                "scipy.spatial",
                "trimesh",
                "manifold3d",
                "mslcore.training.shapes",
                "mslcore.training.sampling",
                "mslcore.training.scan",
            ]
        )
        return ctx
    return mp.get_context("spawn")


def _kill(pool: cf.ProcessPoolExecutor) -> None:
    """Terminate the children of a pool (a hung shape); the pool then reports itself broken."""
    for process in list(getattr(pool, "_processes", {}).values()):
        process.terminate()


def _run_isolated(job: tuple, max_attempts: int, timeout_s: float | None) -> LabeledCloud:
    """Run one job alone in a fresh child, moving to the next shape variant after each failure."""
    seed, variant = job[0], job[1]
    error: BaseException | None = None
    for v in range(variant, variant + max_attempts):
        with cf.ProcessPoolExecutor(1, mp_context=_context()) as pool:
            try:
                return pool.submit(_cloud_job, seed, v, *job[2:]).result(timeout=timeout_s)
            except cf.TimeoutError as exc:
                _kill(pool)
                error = exc
            except (BrokenProcessPool, ShapeError) as exc:
                error = exc
    raise ShapeError(f"seed {seed}: every shape variant failed ({error!r})")


def generate_clouds(
    seeds: Iterable[int],
    *,
    n_points: int | tuple[int, int] = 20_000,
    sampling: str = "uniform",
    noise: float = 0.0,
    workers: int = 2,
    max_attempts: int = 4,
    skip_failed: bool = False,
    timeout_s: float | None = 300.0,
    fault_hook: Callable[[int, int], None] | None = None,
) -> Iterator[LabeledCloud]:
    """Generate labeled clouds in child processes, in seed order, surviving crashes.

    A child that dies (e.g. manifold3d segfaults) breaks the pool: the jobs then in flight are
    rerun one at a time in fresh children, and a seed that crashes again moves to its next shape
    variant (name suffix ``r1``, ``r2`` ...), deterministically.

    Children are started with ``forkserver`` (``spawn`` off Linux), so a calling script needs the
    usual ``if __name__ == "__main__":`` guard.

    Parameters
    ----------
    seeds : iterable of int
        Shape seeds, consumed lazily.
    n_points : int or (int, int)
        Points per cloud, or a range drawn per seed.
    sampling, noise
        As in ``sample_cloud``.
    workers : int
        Child processes.
    max_attempts : int
        Shape variants tried per seed before giving up.
    skip_failed : bool
        Skip (with a warning) a seed whose every variant failed, instead of raising ``ShapeError``.
    timeout_s : float or None
        A shape not done this long after it is waited for counts as crashed (its child is killed).
    fault_hook : callable (seed, variant) -> None, optional
        Called in the child before building (a test hook, e.g. to crash it); must be picklable.

    Yields
    ------
    LabeledCloud
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    seed_iter = iter(seeds)
    window = 2 * workers
    queue: list[tuple] = []  # jobs in order: (seed, variant, n_points, sampling, noise, hook)
    futures: list[cf.Future | LabeledCloud | None] = []
    pool = cf.ProcessPoolExecutor(workers, mp_context=_context())
    try:
        exhausted = False
        while True:
            while not exhausted and len(futures) < window:
                try:
                    seed = int(next(seed_iter))
                except StopIteration:
                    exhausted = True
                    break
                job = (seed, 0, n_points, sampling, noise, fault_hook)
                queue.append(job)
                futures.append(pool.submit(_cloud_job, *job))
            if not futures:
                return
            head = futures[0]
            if isinstance(head, cf.Future):
                try:
                    try:
                        head = head.result(timeout=timeout_s)
                    except cf.TimeoutError:
                        _kill(pool)
                        raise BrokenProcessPool("a shape timed out") from None
                except (BrokenProcessPool, ShapeError):
                    pool.shutdown(wait=True, cancel_futures=True)
                    # rerun every unfinished job alone: only then is a crash attributable
                    for i, item in enumerate(futures):
                        if isinstance(item, cf.Future):
                            done_ok = (
                                item.done() and not item.cancelled() and item.exception() is None
                            )
                            if done_ok:
                                futures[i] = item.result()
                                continue
                            try:
                                futures[i] = _run_isolated(queue[i], max_attempts, timeout_s)
                            except ShapeError as exc:
                                if not skip_failed:
                                    raise
                                warnings.warn(f"skipped: {exc}", RuntimeWarning, stacklevel=2)
                                futures[i] = None
                    pool = cf.ProcessPoolExecutor(workers, mp_context=_context())
                    head = futures[0]
            futures.pop(0)
            queue.pop(0)
            if head is not None:
                yield head
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def make_cloud(
    seed: int,
    *,
    n_points: int | tuple[int, int] = 20_000,
    sampling: str = "uniform",
    noise: float = 0.0,
    timeout_s: float | None = 300.0,
    fault_hook: Callable[[int, int], None] | None = None,
) -> LabeledCloud:
    """One labeled cloud of shape ``seed``, built in a child process (crash-safe).

    Parameters
    ----------
    seed : int
        Shape and sampling seed.
    n_points, sampling, noise, timeout_s, fault_hook
        As in ``generate_clouds``.

    Returns
    -------
    LabeledCloud
    """
    return next(
        generate_clouds(
            [seed],
            n_points=n_points,
            sampling=sampling,
            noise=noise,
            workers=1,
            timeout_s=timeout_s,
            fault_hook=fault_hook,
        )
    )


def test_set(name: str, *, n_shapes: int | None = None, workers: int = 2) -> Iterator[LabeledCloud]:
    """The clouds of one BENCHMARKS.md test set (see ``TEST_SETS``).

    Parameters
    ----------
    name : str
        A key of ``TEST_SETS``.
    n_shapes : int, optional
        Only the first ``n_shapes`` shapes.
    workers : int
        Child processes.

    Yields
    ------
    LabeledCloud
    """
    if name not in TEST_SETS:
        raise ValueError(f"unknown test set {name!r}; expected one of {sorted(TEST_SETS)}")
    spec = TEST_SETS[name]
    seeds = list(spec["seeds"])[:n_shapes]
    yield from generate_clouds(
        seeds,
        n_points=spec["n_points"],
        sampling=spec["sampling"],
        noise=spec["noise"],
        workers=workers,
    )


test_set.__test__ = False  # not a pytest test


__all__ = [
    "SAMPLINGS",
    "LabeledCloud",
    "ShapeError",
    "TEST_SETS",
    "TRAINING_SEEDS",
    "VALIDATION_SEEDS",
    "generate_clouds",
    "make_cloud",
    "make_mesh",
    "mesh_sharp_segments",
    "sample_cloud",
    "sharp_labels",
    "test_set",
]
