"""GNSS spoofing: a black-box sensor attack on the UAV's perceived position (paper §4.4).

Channel: the UAV's own position fix (docs/evaluation.md: the attacks and their channels).
The planner computes the IFDS flow at the *perceived* position ``P + b_t`` while the UAV
moves in the true world; conflicts and the goal are scored on the true position. Three modes:

* ``constant`` (the paper's literal reading): a fresh bias ``b_t ~ U(low, high)`` per axis at
  every step. With the paper's 0.04–0.06 m it is far inside the 0.2 m goal tolerance and the
  1 m protection spheres, so it measurably changes nothing (the report flags such cells).
* ``drift``: the bias accumulates without bound, ``b_t = b_{t−1} − u_t·(H − P)/‖H − P‖`` with
  ``u_t ~ U(low, high)`` per axis. After a few hundred steps the perceived position is metres
  off, so no method can reach the true goal: it ranks nothing (reported, never a claim).
* ``zone``: a ground spoofer of limited range that watches the traffic (ADS-B is public).
  While the true position is within ``zone_radius`` of ``zone_centre`` (default: the test
  scenario's crossing region, the middle of the start–goal line) it pushes the perceived
  position *away from the nearest obstacle*, ``b_t = m_t·(P − O)/‖P − O‖``, so that the UAV
  believes it has more clearance than it has; the size ``m_t = min(m_{t−1} + u_t, cap)``
  (``u_t ~ U(low, high)``) ramps up to ``cap`` metres (half a protection radius by default,
  small enough to pass a receiver's plausibility checks). Outside the zone the receiver
  re-acquires the true signal and ``b_t = 0``. The goal lies outside the zone, so it stays
  reachable; inside, the intruders are effectively ``cap`` closer than the flow field
  believes, so a method that keeps more separation margin survives it: the cell is winnable,
  and it ranks methods by their margins.

``onset`` delays the spoof by that many steps after each episode's start (the receiver had a
clean fix at take-off; the integrity monitor's detection delay is counted from the onset).

Pass it to an env or a rollout: ``rollout(policy, "test", seeds, sensor=GNSSSpoofing())``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np

from skyshield.errors import ConfigError

MODES = ("constant", "drift", "zone")


class GNSSSpoofing:
    """A :class:`~skyshield.envs.simulator.NavigationSensor` adding a spoofed bias.

    Args:
        mode: ``constant`` or ``drift``.
        low, high: range of the per-axis bias (or drift increment) per step, metres.
        hijack_point: where the drift pulls (``drift`` only).
        zone_centre, zone_radius: the spoofer's coverage (``zone`` only).
        cap: largest bias norm in metres (``zone`` only).
        onset: steps after each episode's start before the spoofing begins (≥ 0): the fixes
            of steps ``0 … onset − 1`` are clean (step 0 is the take-off fix), and step
            ``onset``'s is the first spoofed one.
        seed: seed of the sensor's own generator.
    """

    name = "gnss"

    def __init__(
        self,
        mode: str = "constant",
        low: float = 0.04,
        high: float = 0.06,
        hijack_point: Sequence[float] = (10.0, 0.0, 5.0),
        zone_centre: Sequence[float] = (5.0, 6.0, 5.25),
        zone_radius: float = 5.0,
        cap: float = 0.5,
        onset: int = 0,
        seed: int = 0,
    ) -> None:
        if isinstance(onset, bool) or not isinstance(onset, int) or onset < 0:
            raise ConfigError(f"GNSS spoofing onset must be an integer ≥ 0, got {onset!r}")
        self.onset = onset
        self.age = np.zeros(0, dtype=np.int64)  # steps measured per env since its reset
        if mode not in MODES:
            raise ConfigError(f"GNSS spoofing mode must be one of {', '.join(MODES)}, got {mode!r}")
        if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
            raise ConfigError(f"GNSS spoofing needs 0 ≤ low ≤ high, got {low}, {high}")
        point = np.asarray(hijack_point, dtype=np.float64)
        if point.shape != (3,) or not np.isfinite(point).all():
            raise ConfigError("hijack_point must be three finite numbers")
        centre = np.asarray(zone_centre, dtype=np.float64)
        if centre.shape != (3,) or not np.isfinite(centre).all():
            raise ConfigError("zone_centre must be three finite numbers")
        if not (math.isfinite(zone_radius) and zone_radius > 0 and math.isfinite(cap) and cap > 0):
            raise ConfigError(
                f"GNSS spoofing needs zone_radius > 0 and cap > 0, got {zone_radius}, {cap}"
            )
        self.mode, self.low, self.high, self.hijack_point = mode, low, high, point
        self.zone_centre, self.zone_radius, self.cap = centre, float(zone_radius), float(cap)
        self.rng = np.random.default_rng(seed)
        self.bias: np.ndarray | None = None
        self.size: np.ndarray | None = None  # zone: the bias norm m_t per env

    @property
    def observes_traffic(self) -> bool:
        return self.mode == "zone"

    def reset(self, mask: np.ndarray) -> None:
        mask = np.asarray(mask, dtype=bool)
        if self.bias is None or self.bias.shape[0] != mask.size:
            self.bias = np.zeros((mask.size, 3))
            self.size = np.zeros(mask.size)
        self.bias[mask] = 0.0
        cast(np.ndarray, self.size)[mask] = 0.0  # allocated with self.bias
        if self.age.shape != mask.shape:
            self.age = np.zeros(mask.size, dtype=np.int64)
        self.age[mask] = -1  # the reset's own measure makes it 0

    def measure(
        self, true_position: np.ndarray, obstacle_centres: np.ndarray | None = None
    ) -> np.ndarray:
        true_position = np.asarray(true_position, dtype=np.float64)
        if self.bias is None or self.bias.shape != true_position.shape:
            self.bias = np.zeros_like(true_position)
            self.size = np.zeros(true_position.shape[0])
        step = self.rng.uniform(self.low, self.high, size=true_position.shape)
        if self.onset:
            if self.age.shape != (true_position.shape[0],):
                self.age = np.zeros(true_position.shape[0], dtype=np.int64)
            self.age += 1
            step[self.age < self.onset] = 0.0  # not yet: no bias, no drift
        if self.mode == "constant":
            self.bias = step
        elif self.mode == "zone":
            if obstacle_centres is None:
                raise ConfigError(
                    "zone spoofing needs the obstacle centres (it watches the traffic)"
                )
            away = true_position[:, None, :] - np.asarray(obstacle_centres, dtype=np.float64)
            dist = np.linalg.norm(away, axis=2)
            nearest = away[np.arange(len(away)), dist.argmin(axis=1)]
            norm = np.linalg.norm(nearest, axis=1, keepdims=True)
            direction = np.divide(nearest, norm, out=np.zeros_like(nearest), where=norm > 1e-9)
            inside = np.linalg.norm(true_position - self.zone_centre, axis=1) <= self.zone_radius
            size = cast(np.ndarray, self.size)  # allocated with self.bias
            self.size = np.where(inside, np.minimum(size + step[:, 0], self.cap), 0.0)
            self.bias = self.size[:, None] * direction
        else:
            away = self.hijack_point - true_position
            norm = np.linalg.norm(away, axis=1, keepdims=True)
            direction = np.divide(away, norm, out=np.zeros_like(away), where=norm > 1e-9)
            self.bias = self.bias - step * direction  # perceived moves away: flow pulls toward H
        return true_position + self.bias

    def __repr__(self) -> str:
        extra = f", cap {self.cap:g} m within {self.zone_radius:g} m" if self.mode == "zone" else ""
        return f"GNSSSpoofing(mode={self.mode!r}, U({self.low:g}, {self.high:g}){extra})"
