"""Ensembles: several trained models averaged into one, on the descriptors they share.

Networks trained on other shapes from another initialisation err in different places, so the
mean of their calibrated probabilities beats each of them (BENCHMARKS.md says by how much, and
what it costs: one forward pass per member). Members must describe points alike (the same
feature config). The ensemble's thresholds are picked afresh, as ``mslnet train`` picks them,
on validation clouds of a seed that none of its members trained or validated on.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from mslcore import __version__
from mslcore.config import TrainConfig
from mslcore.model import LoadedModel, read_checkpoint, save_model
from mslcore.training.calibration import pick_on_validation, record_thresholds


def combine(
    paths: Sequence[str | Path],
    output: str | Path,
    *,
    threshold_shapes: int | None = None,
    workers: int = 2,
    quiet: bool = False,
    command: str | None = None,
) -> dict:
    """Write one checkpoint holding every network of ``paths``, its thresholds picked on fresh
    validation clouds; returns its card. Raises ValueError for members that do not fit."""
    if len(paths) < 2:
        raise ValueError("an ensemble needs two models or more")
    members = [read_checkpoint(path) for path in paths]
    _, config, first = members[0]
    for path, (_, other, _) in zip(paths[1:], members[1:]):
        differ = config.feature_differences(other)
        if differ:
            raise ValueError(
                f"{path} describes points unlike {paths[0]} ({', '.join(differ)}); "
                "an ensemble's members must be trained on the same features"
            )
    nets = [net for member_nets, _, _ in members for net in member_nets]
    if len({net.thin is not None for net in nets}) > 1:
        raise ValueError("some of the models have a thin-band output and some do not")
    seeds = [int(card.get("training", {}).get("seed", 1)) for _, _, card in members]
    train = TrainConfig(
        seed=max(seeds) + 1,  # validation seeds no member has seen
        noise_levels=tuple(first.get("training", {}).get("noise_levels", TrainConfig.noise_levels)),
        samplings=tuple(first.get("training", {}).get("samplings", TrainConfig.samplings)),
        **({"threshold_shapes": threshold_shapes} if threshold_shapes else {}),
    )
    model = LoadedModel(nets, config, {})
    chosen = pick_on_validation(model, train, workers=workers, quiet=quiet)
    card = {
        "name": first.get("name", "mslnet"),
        "version": __version__,
        "command": command,
        "data": f"an ensemble of {len(nets)} networks, the mean of their probabilities; "
        "each member's training data is in members",
        "training": {
            "seed": train.seed,
            "noise_levels": list(train.noise_levels),
            "samplings": list(train.samplings),
            "threshold_shapes": train.threshold_shapes,
        },
        "config": config.to_dict(),
        "members": [
            {"file": Path(path).name, **{k: v for k, v in card.items() if k not in SHARED}}
            for path, (_, _, card) in zip(paths, members)
        ],
    }
    if model.has_thin:
        card["thin"] = {"band": first.get("thin", {}).get("band")}
    record_thresholds(card, chosen, train)
    save_model(output, nets, config, card)
    return card


SHARED = ("config", "history", "name", "version")
"""Card fields a member's entry leaves out: the ensemble's own, or too long to repeat."""
