"""GNSS spoofing: a black-box sensor attack on the UAV's perceived position (paper §4.4).

The planner computes the IFDS flow at the *perceived* position ``P + b_t`` while the UAV moves
in the true world. ``constant`` (the paper): a fresh bias ``b_t ~ U(low, high)`` per axis at
every step. ``drift``: the bias accumulates, ``b_t = b_{t−1} + u_t·(H − P)/‖H − P‖`` with
``u_t ~ U(low, high)`` per axis, pulling the perceived position away so that the flow steers
the UAV toward the hijack point ``H`` side of the world.

Pass it to an env or a rollout: ``rollout(policy, "test", seeds, sensor=GNSSSpoofing())``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from skyshield.errors import ConfigError

MODES = ("constant", "drift")


class GNSSSpoofing:
    """A :class:`~skyshield.envs.simulator.NavigationSensor` adding a spoofed bias.

    Args:
        mode: ``constant`` or ``drift``.
        low, high: range of the per-axis bias (or drift increment) per step, metres.
        hijack_point: where the drift pulls (``drift`` only).
        seed: seed of the sensor's own generator.
    """

    name = "gnss"

    def __init__(self, mode: str = "constant", low: float = 0.04, high: float = 0.06,
                 hijack_point: Sequence[float] = (10.0, 0.0, 5.0), seed: int = 0) -> None:
        if mode not in MODES:
            raise ConfigError(f"GNSS spoofing mode must be one of {', '.join(MODES)}, "
                              f"got {mode!r}")
        if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
            raise ConfigError(f"GNSS spoofing needs 0 ≤ low ≤ high, got {low}, {high}")
        point = np.asarray(hijack_point, dtype=np.float64)
        if point.shape != (3,) or not np.isfinite(point).all():
            raise ConfigError("hijack_point must be three finite numbers")
        self.mode, self.low, self.high, self.hijack_point = mode, low, high, point
        self.rng = np.random.default_rng(seed)
        self.bias: np.ndarray | None = None

    def reset(self, mask: np.ndarray) -> None:
        mask = np.asarray(mask, dtype=bool)
        if self.bias is None or self.bias.shape[0] != mask.size:
            self.bias = np.zeros((mask.size, 3))
        self.bias[mask] = 0.0

    def measure(self, true_position: np.ndarray) -> np.ndarray:
        true_position = np.asarray(true_position, dtype=np.float64)
        if self.bias is None or self.bias.shape != true_position.shape:
            self.bias = np.zeros_like(true_position)
        step = self.rng.uniform(self.low, self.high, size=true_position.shape)
        if self.mode == "constant":
            self.bias = step
        else:
            away = self.hijack_point - true_position
            norm = np.linalg.norm(away, axis=1, keepdims=True)
            direction = np.divide(away, norm, out=np.zeros_like(away), where=norm > 1e-9)
            self.bias = self.bias - step * direction  # perceived moves away: flow pulls toward H
        return true_position + self.bias

    def __repr__(self) -> str:
        return f"GNSSSpoofing(mode={self.mode!r}, U({self.low:g}, {self.high:g}))"
