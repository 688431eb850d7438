"""The authors' published MSL-Net, as numpy, for the reproduction test in ``test_model.py``.

Reference code, not part of the package: nothing in ``mslcore`` uses it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class OfficialMSLNet:
    """The authors' published per-scale networks (Keras arrays, y = x @ K + b), for comparison.

    weights_dir : folder of NH40.npz, NH64.npz, NH96.npz, avg_*.npz, the authors' Keras weights
    converted to numpy arrays (kept outside the repository, in the shared data folder; never
    shipped). Test-only: ``tests/test_model.py`` checks our descriptors against their output.
    """

    def __init__(self, weights_dir: str | Path, avg: str = "avg_normal0085") -> None:
        weights_dir = Path(weights_dir)
        self.layers = {}
        for s in (40, 64, 96):
            arrays = np.load(next(weights_dir.glob(f"NH{s}_*.npz")))
            n_dense = sum(k.endswith("_kernel") for k in arrays)
            self.layers[s] = [
                (arrays[f"dense{i}_kernel"], arrays[f"dense{i}_bias"]) for i in range(n_dense)
            ]
        avg_arrays = np.load(weights_dir / f"{avg}.npz")
        kern = [k for k in avg_arrays if k.endswith("_kernel")][0]
        bias = kern.replace("_kernel", "_bias")
        self.avg = (avg_arrays[kern], avg_arrays[bias] if bias in avg_arrays else None)

    @staticmethod
    def _dense_stack(x: np.ndarray, layers) -> np.ndarray:
        for i, (kernel, bias) in enumerate(layers):
            x = x @ kernel + (0.0 if bias is None else bias)
            x = np.maximum(x, 0.0) if i < len(layers) - 1 else 1.0 / (1.0 + np.exp(-x))
        return x

    def predict(
        self, descriptors: dict[int, np.ndarray]
    ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """descriptors : {scale: (n, scale) CNC} -> (pooled probability (n,), per-scale probabilities)."""
        per_scale = {
            s: self._dense_stack(descriptors[s], self.layers[s])[:, 0] for s in (40, 64, 96)
        }
        stacked = np.stack([per_scale[s] for s in (40, 64, 96)], axis=1)
        kernel, bias = self.avg
        pooled = self._dense_stack(stacked, [(kernel, bias)])[:, 0]
        return pooled, per_scale
