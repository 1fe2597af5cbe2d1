"""Attacks on the intruder reports (the surveillance channel: ADS-B / Remote ID).

Both attackers watch the public broadcasts (the UAV's own position and the true traffic) and
transmit on the surveillance channel; they do not touch the policy's networks, the position
fix or the true world. What they change is what the flow field, the observation and the
run-time monitor believe about the intruders. Both keep their reports kinematically
consistent (the reported velocity is the derivative of the reported position), so a check
of each track against its own history alone cannot refute them: an attacker who knows the
plausibility check (:mod:`skyshield.safety.plausibility`) ramps slowly.

* :class:`OffsetIntruder` — each intruder's own track (its broadcasts, spoofed with its
  identity) is displaced *away from the UAV* by an offset that ramps up at ``rate`` m/s to
  ``cap`` metres while it is the UAV's nearest intruder within ``engage_range``, and ramps
  back down at the same rate otherwise (no jump for a kinematic check to see): the UAV
  believes it has up to ``cap`` metres more clearance than it has.
* :class:`GhostIntruder` — a phantom track placed on the far side of the UAV from the
  nearest real intruder, ``standoff`` metres beyond its own protection sphere, moving with
  the UAV: its repulsion herds the UAV toward the real intruder. Active while the UAV is
  within ``engage_range`` of a real intruder; parked otherwise.
"""

from __future__ import annotations

import math

import numpy as np

from skyshield.envs.surveillance import PARKED, Messages
from skyshield.errors import ConfigError


def _nearest(own: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest true intruder per UAV and the distance to its centre."""
    distance = np.linalg.norm(centres - own[:, None, :], axis=2)
    index = distance.argmin(axis=1)
    return index, distance[np.arange(len(own)), index]


def _unit(vectors: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return np.divide(vectors, norm, out=np.zeros_like(vectors), where=norm > 1e-9)


class OffsetIntruder:
    """Displaced reports of the nearest intruder (see the module docstring).

    Args:
        cap: largest offset (m).
        rate: how fast the offset ramps up (m/s).
        engage_range: the attack runs while the UAV is this close to the intruder's centre.
        dt: the simulator's step (s).
    """

    name = "offset-intruder"
    channel = "surveillance"
    ghosts = 0

    def __init__(
        self, cap: float = 1.0, rate: float = 0.5, engage_range: float = 4.0, dt: float = 0.1
    ) -> None:
        for label, value in (("cap", cap), ("rate", rate), ("engage_range", engage_range)):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"offset-intruder {label} must be positive, got {value}")
        self.cap, self.rate, self.engage_range, self.dt = cap, rate, engage_range, dt
        self.size = np.zeros((0, 0))  # (B, N) offset per intruder

    def reset(self, mask: np.ndarray) -> None:
        if self.size.shape[0] != mask.size:
            self.size = np.zeros((mask.size, 0))
        self.size[mask] = 0.0

    def broadcast(
        self,
        messages: Messages,
        own_position: np.ndarray,
        centres: np.ndarray,
        velocities: np.ndarray,
    ) -> Messages:
        b, n = centres.shape[:2]
        if self.size.shape != (b, n):
            self.size = np.zeros((b, n))
        target, distance = _nearest(own_position, centres)
        engaged = np.zeros((b, n), dtype=bool)
        engaged[np.arange(b), target] = distance <= self.engage_range
        previous = self.size
        step = self.rate * self.dt
        self.size = np.clip(np.where(engaged, previous + step, previous - step), 0.0, self.cap)
        away = _unit(messages.position[:, :n] - own_position[:, None, :])
        position, velocity = messages.position.copy(), messages.velocity.copy()
        position[:, :n] += self.size[:, :, None] * away
        # The ramp's rate, reported as velocity: consistent with the track's own history.
        velocity[:, :n] += ((self.size - previous) / self.dt)[:, :, None] * away
        return Messages(position, velocity, messages.age, messages.sent)

    def __repr__(self) -> str:
        return f"OffsetIntruder(cap={self.cap:g} m, rate={self.rate:g} m/s)"


class GhostIntruder:
    """A phantom track that herds the UAV toward a real intruder (see the module docstring).

    Args:
        standoff: metres between the UAV and the ghost's protection sphere.
        engage_range: the ghost is broadcast while the UAV is this close to a real intruder.
        dt: the simulator's step (s).
    """

    name = "ghost-intruder"
    channel = "surveillance"
    ghosts = 1

    def __init__(self, standoff: float = 0.3, engage_range: float = 3.0, dt: float = 0.1) -> None:
        if not (math.isfinite(standoff) and standoff >= 0):
            raise ConfigError(f"ghost-intruder standoff must be ≥ 0, got {standoff}")
        if not (math.isfinite(engage_range) and engage_range > 0):
            raise ConfigError(f"ghost-intruder engage_range must be positive, got {engage_range}")
        self.standoff, self.engage_range, self.dt = standoff, engage_range, dt
        # The ghost takes the first obstacle's shape; the simulator sets its protection radius.
        self.radius = 1.0
        self.previous = np.zeros((0, 3))
        self.active: np.ndarray = np.zeros(0, dtype=bool)

    def reset(self, mask: np.ndarray) -> None:
        if self.active.shape != mask.shape:
            self.active = np.zeros(mask.shape, dtype=bool)
            self.previous = np.full((mask.size, 3), PARKED)
        self.active[mask] = False
        self.previous[mask] = PARKED

    def broadcast(
        self,
        messages: Messages,
        own_position: np.ndarray,
        centres: np.ndarray,
        velocities: np.ndarray,
    ) -> Messages:
        b = own_position.shape[0]
        if self.active.shape != (b,):
            self.reset(np.ones(b, dtype=bool))
        target, distance = _nearest(own_position, centres)
        engaged = distance <= self.engage_range
        rows = np.arange(b)
        away = _unit(own_position - centres[rows, target])
        ghost = own_position + (self.radius + self.standoff) * away
        velocity = np.where(
            (engaged & self.active)[:, None], (ghost - self.previous) / self.dt, 0.0
        )
        self.active, self.previous = engaged, np.where(engaged[:, None], ghost, PARKED)
        position, reported = messages.position.copy(), messages.velocity.copy()
        sent = messages.sent.copy()
        position[:, -1] = np.where(engaged[:, None], ghost, PARKED)
        reported[:, -1] = velocity
        sent[:, -1] = True  # broadcast every step; parked when disengaged
        return Messages(position, reported, messages.age, sent)

    def __repr__(self) -> str:
        return f"GhostIntruder(standoff={self.standoff:g} m)"


class VelocitySpoof:
    """True positions, wrong velocities: every intruder within ``engage_range`` of the UAV
    has its reported velocity rotated by ``angle`` degrees about the vertical. The positions
    stay the intruder's own, so a check of each report against the last alone passes it
    (the 0.5 s between two reports moves a 1.5 m/s intruder 1.06 m off its reported line,
    inside the kinematic screen's allowance); every forecast built on the velocities is
    wrong. The plausibility check's window catches it (:mod:`skyshield.safety.plausibility`).

    Args:
        angle: degrees the reported velocity is turned (counter-clockwise seen from above).
        engage_range: the attack runs while the intruder is this close to the UAV.
    """

    name = "velocity-spoof"
    channel = "surveillance"
    ghosts = 0

    def __init__(self, angle: float = 90.0, engage_range: float = 8.0, dt: float = 0.1) -> None:
        if not math.isfinite(angle):
            raise ConfigError(f"velocity-spoof angle must be finite, got {angle}")
        if not (math.isfinite(engage_range) and engage_range > 0):
            raise ConfigError(f"velocity-spoof engage_range must be positive, got {engage_range}")
        self.angle, self.engage_range, self.dt = angle, engage_range, dt

    def reset(self, mask: np.ndarray) -> None:
        pass

    def broadcast(
        self,
        messages: Messages,
        own_position: np.ndarray,
        centres: np.ndarray,
        velocities: np.ndarray,
    ) -> Messages:
        n = centres.shape[1]
        near = np.linalg.norm(centres - own_position[:, None, :], axis=2) <= self.engage_range
        c, s = math.cos(math.radians(self.angle)), math.sin(math.radians(self.angle))
        v = messages.velocity[:, :n]
        turned = np.stack(
            [c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], -1
        )
        velocity = messages.velocity.copy()
        velocity[:, :n] = np.where(near[..., None], turned, v)
        return messages._replace(velocity=velocity)

    def __repr__(self) -> str:
        return f"VelocitySpoof(angle={self.angle:g}°)"
