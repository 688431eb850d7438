"""MSL-Net (Section III-D, Fig. 6): one MLP channel per scale, weighted average pooling, softmax.

Checkpoints hold a ``state_dict`` and the architecture (or, for an ensemble, a list of such
``members``), the ``DetectConfig`` the features were made with and a model card; never a
pickled module.
"""

from __future__ import annotations

import copy
import io
import json
import os
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np

# OpenMP threads (torch's and numba's share one libgomp) that wait by spinning lose whole time
# slices at every barrier when a busy machine deschedules a partner: on 2 shared cores one
# 100k-point inference took 2.3 s instead of 0.25 s. Sleeping waits cost a few percent when the
# machine is idle. Read once, when torch loads libgomp, so an explicit setting still wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from torch import nn  # noqa: E402

from mslcore.config import DEFAULT_MODEL, FEATURE_VERSION, DetectConfig

#: checkpoints' bytes by path (None: the shipped one) that ``read_checkpoint`` reads instead of
#: the file (``pin_checkpoint``)
_PINNED: dict[str | None, bytes] = {}


def _mlp(sizes: list[int], dropout: float = 0.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
        if dropout:
            layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


class MSLNet(nn.Module):
    """Multi-scale Laplace network.

    scales : neighbourhood sizes (one channel each); n_features : channels per neighbour.
    hidden : widths of each channel's MLP after the first (expanding) layer; embed : the width of
    the reduced vector each channel ends in. The three vectors are pooled by a learned weighted
    average (softmax weights), then a two-way classifier gives logits. thin_head : a third
    logit, from the same pooled vector, for the thin band (``DetectConfig.band == "thin"``).
    Inputs are standardised by buffers ``mean``/``std`` fitted on the training set.
    """

    def __init__(
        self,
        scales: tuple[int, ...] = (40, 64, 96),
        n_features: int = 3,
        hidden: tuple[int, ...] = (128, 64, 32),
        embed: int = 16,
        n_extra: int = 0,
        thin_head: bool = False,
    ) -> None:
        super().__init__()
        if not scales or n_features < 1 or embed < 1:
            raise ValueError(
                f"bad architecture: scales={scales}, n_features={n_features}, embed={embed}"
            )
        self.scales, self.n_features = tuple(scales), int(n_features)
        self.hidden, self.embed, self.n_extra = tuple(hidden), int(embed), int(n_extra)
        self.widths = [s * n_features + self.n_extra for s in self.scales]
        self.branches = nn.ModuleList(_mlp([w, *hidden, embed]) for w in self.widths)
        self.pool_weights = nn.Parameter(torch.zeros(len(self.scales)))
        self.classifier = nn.Linear(embed, 2)
        self.thin = nn.Linear(embed, 1) if thin_head else None
        self.register_buffer("mean", torch.zeros(sum(self.widths)))
        self.register_buffer("std", torch.ones(sum(self.widths)))

    def architecture(self) -> dict:
        return {
            "scales": list(self.scales),
            "n_features": self.n_features,
            "hidden": list(self.hidden),
            "embed": self.embed,
            "n_extra": self.n_extra,
            "thin_head": self.thin is not None,
        }

    @torch.no_grad()
    def fold_standardisation(self) -> MSLNet:
        """Fold the input standardisation into each channel's first layer (faster inference)."""
        offset = 0
        for branch, width in zip(self.branches, self.widths):
            first = branch[0]
            mean, std = self.mean[offset : offset + width], self.std[offset : offset + width]
            first.weight /= std
            first.bias -= first.weight @ mean
            offset += width
        self.mean.zero_()
        self.std.fill_(1.0)
        self.folded = True
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x : (b, sum(widths)) descriptors, scales concatenated -> (b, 2) logits (not sharp,
        sharp), plus a third column, the thin band's logit, with ``thin_head``."""
        if not getattr(self, "folded", False):
            x = (x - self.mean) / self.std
        parts = torch.split(x, self.widths, dim=1)
        vectors = torch.stack([b(p) for b, p in zip(self.branches, parts)], dim=1)  # (b, f, embed)
        weights = torch.softmax(self.pool_weights, dim=0)
        pooled = (vectors * weights[None, :, None]).sum(dim=1)
        logits = self.classifier(pooled)
        return logits if self.thin is None else torch.cat([logits, self.thin(pooled)], dim=1)


class LoadedModel:
    """One network, or an ensemble of networks on the same descriptors, with the config its
    features need, its card, and a batched ``predict`` (an ensemble's is its members' mean)."""

    def __init__(
        self, nets: MSLNet | list[MSLNet], config: DetectConfig, card: dict, device: str = "cpu"
    ) -> None:
        nets = [nets] if isinstance(nets, MSLNet) else list(nets)
        if not nets:
            raise ValueError("a model needs at least one network")
        self.nets = [copy.deepcopy(n).fold_standardisation().to(device).eval() for n in nets]
        self.config = config
        self.card = card
        self.device = device

    @property
    def threshold(self) -> float:
        return float(self.card.get("threshold", 0.6))

    @property
    def has_thin(self) -> bool:
        return all(net.thin is not None for net in self.nets)

    def threshold_for(self, band: str) -> float:
        """The model card's threshold of a band's output."""
        if band == "thin":
            self.require(band)
            return float(self.card.get("thin", {}).get("threshold", 0.5))
        return self.threshold

    def min_points_for(self, band: str) -> int:
        """The model card's smallest group of detections kept for a band (0: keep all)."""
        section = self.card.get("thin", {}) if band == "thin" else self.card
        return int(section.get("min_feature_points", 0))

    def require(self, band: str) -> None:
        """Raise ValueError when the network has no output for ``band``."""
        if band == "thin" and not self.has_thin:
            raise ValueError(
                f"model {self.info['name']} {self.info['version']} has no thin-band output; "
                "use band 'standard' or a model trained with one"
            )

    @property
    def info(self) -> dict[str, str]:
        return {
            "name": str(self.card.get("name", "mslnet")),
            "version": str(self.card.get("version", "0")),
        }

    def predict(
        self,
        descriptors: np.ndarray,
        *,
        band: str = "standard",
        batch_size: int = 32768,
        progress=None,
    ) -> np.ndarray:
        """descriptors : (n, width) float32 -> (n,) float32 probability of the sharp class
        (of the thin band with ``band="thin"``)."""
        return self.predict_bands(descriptors, (band,), batch_size=batch_size, progress=progress)[
            band
        ]

    @torch.inference_mode()
    def predict_bands(
        self,
        descriptors: np.ndarray,
        bands: tuple[str, ...] = ("standard",),
        *,
        batch_size: int = 32768,
        progress=None,
    ) -> dict[str, np.ndarray]:
        """Each band's (n,) float32 probabilities from one forward pass per network (the heads
        share it); an ensemble averages its members' calibrated probabilities."""
        for band in bands:
            self.require(band)
        n = len(descriptors)
        out = {band: np.empty(n, dtype=np.float32) for band in bands}
        for start in range(0, n, batch_size):
            batch = torch.from_numpy(descriptors[start : start + batch_size]).to(self.device)
            logits = [net(batch) for net in self.nets]
            for band in bands:
                p = sum(_probability(z, band) for z in logits) / len(logits)
                out[band][start : start + batch_size] = p.cpu().numpy()
            if progress is not None:
                progress(min(1.0, (start + batch_size) / n))
        return out


def _probability(logits: torch.Tensor, band: str) -> torch.Tensor:
    """A band's sharp probability from a network's logits (the thin band has its own logit)."""
    if band == "thin":
        return torch.sigmoid(logits[:, 2])
    return torch.softmax(logits[:, :2], dim=1)[:, 1]


def save_model(
    path: str | Path, nets: MSLNet | list[MSLNet], config: DetectConfig, card: dict
) -> None:
    """Write the network(s) (state_dict + architecture), feature config and card (atomic)."""
    nets = [nets] if isinstance(nets, MSLNet) else list(nets)
    members = [{"state_dict": n.state_dict(), "architecture": n.architecture()} for n in nets]
    checkpoint = {
        **(members[0] if len(members) == 1 else {"members": members}),
        "config": config.to_dict(),
        "feature_version": FEATURE_VERSION,
        "card": card,
    }
    _write_checkpoint(Path(path), checkpoint)


def rewrite_card(path: str | Path, card: dict) -> None:
    """Replace a checkpoint's card (and its JSON copy), the weights untouched (atomic)."""
    path = Path(path)
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    checkpoint["card"] = card
    _write_checkpoint(path, checkpoint)


def _write_checkpoint(path: Path, checkpoint: dict) -> None:
    """The checkpoint and its card's JSON copy beside it, each whole or not at all
    (``write_atomically``): a disk that fills or a run stopped mid-write leaves the old files
    and no temporary one (a half-written ``model.pt.tmp`` stayed)."""
    from mslcore.io import write_atomically

    write_atomically(path, lambda stream: torch.save(checkpoint, stream))
    card = (json.dumps(checkpoint["card"], indent=2) + "\n").encode()
    write_atomically(path.with_suffix(".json"), lambda stream: stream.write(card))


@lru_cache(maxsize=4)
def load_model(path: str | None = None, device: str = "cpu") -> LoadedModel:
    """Load a checkpoint (the shipped default when ``path`` is None); cached per (path, device)."""
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "device 'cuda' was asked for but no CUDA device is available; use --device cpu"
        )
    return LoadedModel(*read_checkpoint(path), device)


def pin_checkpoint(path: str | None, data: bytes) -> None:
    """Make ``read_checkpoint(path)`` (and so ``load_model``) read ``data``, the checkpoint's
    bytes as read once, instead of the file: a worker keeps the model it started with,
    whatever becomes of the file after (``worker.process``)."""
    _PINNED[str(path) if path else None] = data
    load_model.cache_clear()


def read_checkpoint(path: str | Path | None = None) -> tuple[list[MSLNet], DetectConfig, dict]:
    """A checkpoint's networks (as trained, not folded), feature config and card."""
    file = Path(path) if path else DEFAULT_MODEL
    pinned = _PINNED.get(str(path) if path else None)
    if pinned is None and not file.is_file():
        raise FileNotFoundError(f"model file not found: {file}")
    try:
        with warnings.catch_warnings():  # torch's note on a plain pickle's protocol: not ours
            warnings.simplefilter("ignore")
            source = file if pinned is None else io.BytesIO(pinned)
            ckpt = torch.load(source, map_location="cpu", weights_only=True)
        nets = [_network(member) for member in ckpt.get("members", [ckpt])]
    except Exception as exc:  # torch.load raises many types for a foreign file
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if first_line.startswith("Weights only load failed"):  # torch's advice is to run it
            first_line = "a pickle of more than tensors; not loaded, as that could run its code"
        raise ValueError(f"{file} is not an mslnet checkpoint ({first_line})") from None
    if ckpt.get("feature_version", 1) != FEATURE_VERSION:
        raise ValueError(
            f"{file} was trained on descriptors of feature version {ckpt.get('feature_version', 1)}, "
            f"this mslnet computes version {FEATURE_VERSION}; retrain it with `mslnet train`"
        )
    try:
        config = DetectConfig.from_dict(ckpt["config"])
    except (KeyError, TypeError, AttributeError, ValueError) as exc:  # none, not a dict, bad values
        reason = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
        raise ValueError(f"{file} is not an mslnet checkpoint (its config: {reason})") from None
    wrong = [net.n_extra for net in nets if net.n_extra != config.extra_width]
    if wrong:
        raise ValueError(
            f"{file}: its config asks for {config.extra_width} extra inputs per scale, "
            f"its network takes {wrong[0]}"
        )
    return nets, config, ckpt.get("card", {})


def _network(member: dict) -> MSLNet:
    arch = member["architecture"]
    net = MSLNet(
        tuple(arch["scales"]),
        arch["n_features"],
        tuple(arch["hidden"]),
        arch["embed"],
        arch.get("n_extra", 0),
        arch.get("thin_head", False),
    )
    net.load_state_dict(member["state_dict"])
    if not all(torch.isfinite(weights).all() for weights in net.state_dict().values()):
        raise ValueError("its weights hold NaN or infinite values")
    return net
