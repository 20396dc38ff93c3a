"""The one definition of the global descriptor that encoder, index, manifest and API share."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class DescriptorSpec:
    """What a descriptor is: its size, dtype, normalisation and the metric that compares them.

    Descriptors are L2-normalised, so inner product equals cosine similarity and the squared
    Euclidean distance is ``2 - 2 * score``.
    """

    dim: int = 256
    dtype: str = "float32"
    normalization: str = "l2"
    metric: str = "inner_product"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DescriptorSpec:
        return cls(**{k: d[k] for k in ("dim", "dtype", "normalization", "metric")})

    def check(self, descriptors: np.ndarray, atol: float = 1e-3) -> None:
        """Raise ValueError when an array does not obey this spec."""
        if descriptors.ndim != 2 or descriptors.shape[1] != self.dim:
            raise ValueError(f"descriptors must be (n, {self.dim}), got {descriptors.shape}")
        if descriptors.dtype != np.dtype(self.dtype):
            raise ValueError(f"descriptors must be {self.dtype}, got {descriptors.dtype}")
        norms = np.linalg.norm(descriptors, axis=1)
        if len(norms) and not np.allclose(norms, 1.0, atol=atol):
            raise ValueError(f"descriptors must be unit norm, got norms in [{norms.min()}, {norms.max()}]")

    @staticmethod
    def distance_from_score(score: np.ndarray | float) -> np.ndarray | float:
        """Euclidean distance between unit vectors whose inner product is ``score``."""
        return np.sqrt(np.maximum(2.0 - 2.0 * np.asarray(score, dtype=np.float64), 0.0))


DESCRIPTOR_SPEC = DescriptorSpec()
