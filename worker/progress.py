"""A job's overall progress through its steps, declared once: what ``progress`` and ``stage``
read while it runs, for the dashboard and ``mslnet submit``'s bar.

A job's steps and their shares of its progress:

- a whole cloud: its detection (``detect``'s stages, ``mslcore.pipeline.STAGE_SHARES``), then
  ``write`` (its results), then ``curves`` (when asked);
- a cloud in tiles (``worker.tiled``): ``planning``, ``tiles`` (tiles done / total), then
  ``assembling``, ``write``, ``curves``. Their shares are the steps' times measured on 10M-point
  jobs on 2 cores (BENCHMARKS.md): a CAD part (planning 5.6 s, tiles 148 s, write 4.3 s,
  curves about 1 s) and a noisy dense scan (planning 25 s, tiles 20 min, assembling 30 s, write
  18 s, curves 75 s): the tiles are most of any large job's time, and the last steps a few
  per cent each, which they are given so that the bar still moves through them.

A job without curves shares the same among the steps it runs. Each step's own fraction moves
it within its share, and the progress never goes back (``JobProgress``).
"""

from __future__ import annotations

#: the steps of a job described whole, after its detection's own stages
WHOLE_SHARES = {"detect": 0.86, "write": 0.03, "curves": 0.11}
#: the steps of a job split into tiles
TILED_SHARES = {"planning": 0.04, "tiles": 0.85, "assembling": 0.04, "write": 0.03, "curves": 0.04}


def shares(table: dict[str, float], curves: bool) -> dict[str, float]:
    """``table``'s steps that a job runs (``curves`` only when asked), scaled to sum to 1."""
    steps = {step: s for step, s in table.items() if curves or step != "curves"}
    total = sum(steps.values())
    return {step: s / total for step, s in steps.items()}


def tile_progress(done: int, total: int, curves: bool) -> float:
    """A tiled job's progress once it is planned and ``done`` of its ``total`` tiles are."""
    tiled = shares(TILED_SHARES, curves)
    return round(tiled["planning"] + tiled["tiles"] * done / max(total, 1), 4)


class JobProgress:
    """``(stage, fraction of that stage)`` reports of a job's task -> its overall progress.

    ``tiled``: the task assembles a job's tiles (its steps start at ``assembling``); else it
    detects a whole cloud (or plans one for tiles, which reports no progress of its own).
    ``start``: the progress the job has made already (its tiles', an earlier attempt's).
    A stage that is no step of the job's is one of ``detect``'s (its ``OverallProgress``).
    """

    def __init__(self, *, tiled: bool, curves: bool, start: float = 0.0) -> None:
        from mslcore.pipeline import OverallProgress

        self.detection = OverallProgress()
        table = shares(TILED_SHARES if tiled else WHOLE_SHARES, curves)
        steps = ["assembling", "write", "curves"] if tiled else ["detect", "write", "curves"]
        steps = [step for step in steps if step in table]
        left = sum(table[step] for step in steps)
        self.spans, at = {}, 0.0  # each step's (start, width) in the job's overall progress
        for step in steps:
            width = table[step] / left * (1.0 - start) if left else 0.0
            self.spans[step] = (start + at, width)
            at += width
        self.last = start

    def __call__(self, stage: str, fraction: float) -> float:
        fraction = max(0.0, min(1.0, fraction))
        if stage in self.spans and stage != "detect":
            begin, width = self.spans[stage]
        elif "detect" in self.spans:
            begin, width = self.spans["detect"]
            fraction = self.detection(stage, fraction)
        else:  # a planner's stages: its tiles' progress is recorded with them
            return self.last
        self.last = max(self.last, min(0.99, begin + width * fraction))
        return round(self.last, 4)
