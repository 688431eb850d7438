"""Train the ablation models (the paper's Tables IX-XI on our data) and run ``mslnet eval`` with them.

Each variant changes one thing of the default ``DetectConfig`` and is trained with the same small
``TrainConfig`` as a reference model of the default config, so the rows compare like with like
(the shipped model, trained longer, is the ``mslnet`` row). Models go to a cache folder, keyed by
their settings, and are reused on the next run.

    python bench/eval_all.py                          # 80 training shapes per variant, all sets
    python bench/eval_all.py --tiny -o /tmp/ablation  # a smoke test: 6 shapes, 1 epoch, --quick eval
    python bench/eval_all.py --variants pca-normals,knn -- --sets clean,noise030 --shapes 20
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

from mslcore.config import DetectConfig, TrainConfig

VARIANTS: dict[str, dict] = {
    "reference": {},  # the default config, trained like the others
    "pca-normals": {"normals": "pca"},
    "knn": {"neighbourhood": "knn"},
    "single-40": {"scales": (40,)},
    "single-64": {"scales": (64,)},
    "single-96": {"scales": (96,)},
    "value-serialisation": {"serialization": "value"},
    "no-eigenvalues": {"eigenvalues": False},
    "no-edge-fit": {"edge_fit": False},
    "faithful": {"features": ("cnc",), "eigenvalues": False, "roughness": False, "edge_fit": False},
}
"""Ablation name -> changes to ``DetectConfig()``: PCA vs robust normals, k-NN vs DIN, single
scale vs multi-scale, value vs distance serialisation (the paper's CNC order), without the
neighbourhood eigenvalue inputs, without the two-plane edge fit, and the paper's input alone (CNC
only, no per-neighbourhood extras: "faithful")."""


def _default_cache() -> Path:
    base = os.environ.get("MSLNET_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "mslnet"
    )
    return Path(base) / "ablations"


def model_path(cache: Path, name: str, config: DetectConfig, train: TrainConfig) -> Path:
    """Cache file of a variant: its name plus a hash of everything that shapes the model."""
    key = json.dumps(
        {"config": config.to_dict(), "train": train.__dict__}, sort_keys=True, default=list
    )
    return cache / f"{name}-{hashlib.sha1(key.encode()).hexdigest()[:10]}.pt"


def train_variants(
    names: list[str], cache: Path, train: TrainConfig, *, workers: int = 1, quiet: bool = False
) -> dict[str, Path]:
    """Train (or reuse) the models of the named variants; returns name -> checkpoint path."""
    from mslcore.training.train import train_model

    cache.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name in names:
        config = DetectConfig().with_(**VARIANTS[name])
        path = model_path(cache, name, config, train)
        if not path.is_file():
            print(f"training {name} -> {path}", file=sys.stderr)
            card = train_model(path, config=config, train=train, workers=workers, quiet=quiet)
            print(
                f"  threshold {card['threshold']}, validation F1 {card['validation']['mean_f1_at_threshold']}",
                file=sys.stderr,
            )
        paths[name] = path
    return paths


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    eval_args: list[str] = []
    if "--" in argv:
        at = argv.index("--")
        argv, eval_args = argv[:at], argv[at + 1 :]
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], epilog="arguments after -- go to mslnet eval"
    )
    parser.add_argument(
        "--variants", default=",".join(VARIANTS), help="comma list of " + ", ".join(VARIANTS)
    )
    parser.add_argument("--train-shapes", type=int, default=80)
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--cache", type=Path, default=_default_cache())
    parser.add_argument("-o", "--output-dir", type=Path, default=Path("eval-results/ablations"))
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument(
        "--tiny",
        action="store_true",
        help="smoke test: 6 training shapes, 1 epoch, and a --quick evaluation",
    )
    args = parser.parse_args(argv)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    if args.tiny:
        train = TrainConfig(
            n_shapes=6,
            max_epochs=1,
            patience=1,
            learning_rate=2e-3,
            batch_size=1024,
            validation_shapes=2,
            threshold_shapes=2,
        )
    else:
        train = TrainConfig(
            n_shapes=args.train_shapes,
            max_epochs=args.epochs,
            patience=4,
            learning_rate=2e-3,
            batch_size=1024,
            validation_shapes=16,
            threshold_shapes=80,
        )
    paths = train_variants(names, args.cache, train, workers=args.workers, quiet=args.tiny)

    from mslcore.cli.eval import add_eval

    eval_parser = argparse.ArgumentParser(prog="mslnet")
    add_eval(eval_parser.add_subparsers())
    extra = [x for name, path in paths.items() for x in ("--extra-model", f"{name}={path}")]
    defaults = ["--quick"] if args.tiny else []
    if not any(a.startswith("--methods") for a in eval_args):
        defaults += ["--methods", "mslnet,pca"]
    eval_ns = eval_parser.parse_args(
        ["eval", *defaults, "-o", str(args.output_dir), *extra, *eval_args]
    )
    return eval_ns.func(eval_ns)


if __name__ == "__main__":
    sys.exit(main())
