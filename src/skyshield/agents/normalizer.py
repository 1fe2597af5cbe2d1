"""Observation normaliser with running mean and variance, per member (saved with the agent)."""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def standardize(x: Array, mean: Array, std: Array, clip: float) -> Array:
    """``clip((x − mean) / std, ±clip)``: the one normalisation every agent path uses, for
    NumPy arrays or torch tensors, in their own dtype."""
    z: Array = (x - mean) / std
    if isinstance(z, torch.Tensor):
        return z.clamp(-clip, clip)
    return np.clip(z, -clip, clip)


class RunningNormalizer:
    """Per-dimension running mean and variance (Chan et al.'s parallel update).

    ``normalize(x) = clip((x − mean) / sqrt(var + eps), ±clip)``. The attacks' ε is measured
    in these normalised units (docs/agents.md).

    Args:
        dim: observation size.
        members: if given, one set of statistics per member: ``mean`` is ``(members, dim)``,
            :meth:`update` takes ``(members, n, dim)`` and :meth:`normalize` ``(members, …, dim)``.
        clip: bound of the normalised values.
        eps: added to the variance.
    """

    def __init__(
        self, dim: int, members: int | None = None, clip: float = 10.0, eps: float = 1e-8
    ) -> None:
        lead = () if members is None else (int(members),)
        self.mean = np.zeros((*lead, dim))
        self.var = np.ones((*lead, dim))
        self.count = np.zeros(lead)
        self.clip = float(clip)
        self.eps = float(eps)

    def update(self, batch: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Fold a batch of finite observations (``(n, dim)``, or ``(members, n, dim)``) in;
        members where ``mask`` is false are left unchanged."""
        lead = self.mean.shape[:-1]
        batch = np.asarray(batch, dtype=np.float64).reshape(*lead, -1, self.mean.shape[-1])
        if not np.isfinite(batch).all():
            raise ValueError("normaliser update with non-finite observations")
        n = batch.shape[-2]
        if n == 0:
            return
        weight = np.full(lead, float(n)) if mask is None else np.where(mask, float(n), 0.0)
        mean, var = batch.mean(axis=-2), batch.var(axis=-2)
        total = self.count + weight
        share = np.divide(weight, total, out=np.zeros_like(total), where=total > 0)[..., None]
        delta = mean - self.mean
        self.var = self.var * (1 - share) + var * share + delta**2 * share * (1 - share)
        self.mean = self.mean + delta * share
        self.count = total

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var + self.eps)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Normalised ``obs``, as float32. Per-member statistics broadcast over the middle
        axes of ``(members, …, dim)``."""
        obs = np.asarray(obs, dtype=np.float64)
        mean, std = self.mean, self.std
        if mean.ndim == 2:
            shape = (mean.shape[0],) + (1,) * (obs.ndim - 2) + (mean.shape[1],)
            mean, std = mean.reshape(shape), std.reshape(shape)
        return standardize(obs, mean, std, self.clip).astype(np.float32)

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, std)`` as float32 tensors, for the networks' torch paths."""
        return torch.from_numpy(self.mean).float(), torch.from_numpy(self.std).float()

    def member(self, index: int) -> RunningNormalizer:
        """A single-member copy of member ``index``'s statistics."""
        single = RunningNormalizer(self.mean.shape[-1], clip=self.clip, eps=self.eps)
        single.load_state_dict({k: v[index] for k, v in self.state_dict().items()})
        return single

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count.copy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        mean, var = np.asarray(state["mean"], float), np.asarray(state["var"], float)
        count = np.asarray(state["count"], float).reshape(self.count.shape)
        if mean.shape != self.mean.shape or var.shape != self.var.shape:
            raise ValueError(f"normaliser expects shape {self.mean.shape}, got {mean.shape}")
        if not (
            np.isfinite(mean).all()
            and np.isfinite(var).all()
            and (var >= 0).all()
            and np.isfinite(count).all()
            and (count >= 0).all()
        ):
            raise ValueError("normaliser statistics are not finite and non-negative")
        self.mean, self.var, self.count = mean.copy(), var.copy(), count.copy()
