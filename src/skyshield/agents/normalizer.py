"""Observation normaliser with running mean and standard deviation (saved with the agent)."""

from __future__ import annotations

import numpy as np


class RunningNormalizer:
    """Per-dimension running mean and variance (Chan et al.'s parallel update).

    ``normalize(x) = clip((x − mean) / sqrt(var + eps), ±clip)``. The attacks' ε is measured
    in these normalised units (DESIGN.md §5).

    Args:
        dim: observation size.
        clip: bound of the normalised values.
        eps: added to the variance.
    """

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        self.mean = np.zeros(dim)
        self.var = np.ones(dim)
        self.count = 0.0
        self.clip = float(clip)
        self.eps = float(eps)

    def update(self, batch: np.ndarray) -> None:
        """Fold a ``(B, dim)`` batch of finite observations into the statistics."""
        batch = np.asarray(batch, dtype=np.float64).reshape(-1, self.mean.size)
        if not np.isfinite(batch).all():
            raise ValueError("normaliser update with non-finite observations")
        n = batch.shape[0]
        if n == 0:
            return
        mean, var = batch.mean(axis=0), batch.var(axis=0)
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var + self.eps)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Normalised ``obs`` (any leading shape), as float32."""
        z = (np.asarray(obs, dtype=np.float64) - self.mean) / self.std
        return np.clip(z, -self.clip, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean.copy(), "var": self.var.copy(),
                "count": np.array([self.count])}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        mean, var = np.asarray(state["mean"], float), np.asarray(state["var"], float)
        if mean.shape != self.mean.shape or var.shape != self.var.shape:
            raise ValueError(f"normaliser expects dimension {self.mean.size}, got {mean.shape}")
        if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all()):
            raise ValueError("normaliser statistics are not finite and non-negative")
        self.mean, self.var = mean.copy(), var.copy()
        self.count = float(np.asarray(state["count"]).reshape(-1)[0])
