"""Reachable sets: every position an intruder can be at, from its last trusted state.

An intruder whose last trusted report gives position ``p`` and velocity ``v``, valid ``τ``
seconds ago (the report's age), flying inside a performance envelope (speed at most
``V``, acceleration at most ``A``: :class:`~skyshield.envs.intruders.Envelope`), with the
report's declared accuracy ``εp`` (position) and ``εv`` (velocity), is at look-ahead time
``t`` (``T = t + τ`` after the report) inside both balls

* ``|x − (p + v T)| ≤ εp + εv T + A T² / 2`` (its acceleration is bounded), and
* ``|x − p| ≤ εp + V T`` (its speed is bounded),

so the gap from a point to the intruder's protection sphere is at least the larger of the
gaps to the two balls, minus the sphere's radius. The turn-rate limit is not used (the set is
larger than the true one: conservative). :func:`reachable_sets` computes both balls for every
intruder of a batch over a look-ahead; the monitor's rollout
(:func:`~skyshield.safety.monitor.predict_assured_clearance`) scores a candidate against them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from skyshield.envs.intruders import Envelope
from skyshield.envs.simulator import NavigationData

#: The envelope assumed for an intruder whose class declares none: twice the path library's
#: largest speed (2.5 m/s) and acceleration (4.06 m/s², its reversals left out).
DEFAULT_ENVELOPE = Envelope(max_speed=5.0, max_acceleration=8.2, max_turn_rate=360.0)


class ReachableSets(NamedTuple):
    """Two balls per intruder and look-ahead step whose intersection holds the intruder.

    Attributes:
        centres: ``(2, T + 1, B, N, 3)`` the balls' centres (acceleration-bounded, then
            speed-bounded).
        radius: ``(2, T + 1, B, N)`` their radii (metres; the protection sphere not
            included).
    """

    centres: np.ndarray
    radius: np.ndarray

    @property
    def steps(self) -> int:
        return self.centres.shape[1] - 1


def reachable_sets(
    nav: NavigationData,
    steps: int,
    max_speed: np.ndarray | float = DEFAULT_ENVELOPE.max_speed,
    max_acceleration: np.ndarray | float = DEFAULT_ENVELOPE.max_acceleration,
    position_accuracy: np.ndarray | float = 0.0,
    velocity_accuracy: np.ndarray | float = 0.0,
    inflate: np.ndarray | float = 0.0,
    trusted: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> ReachableSets:
    """Every intruder's reachable set over look-ahead steps ``0 … steps`` (module docstring).

    Args:
        nav: the navigation data of ``B`` UAVs; the trusted state of each intruder is its
            last accepted report where the reports are stale (``nav.reports``: position,
            velocity and age), else the report of the step itself.
        steps: look-ahead steps (≥ 1).
        max_speed, max_acceleration: the envelope, scalars or ``(B, N)`` per intruder.
        position_accuracy, velocity_accuracy: the reports' declared accuracy (m, m/s),
            scalars or ``(B, N)``.
        inflate: metres added to every radius, scalar or ``(B,)`` per UAV: the UAV's own
            position bound (a GNSS protection level).
        trusted: ``(B, N, 3)`` positions, ``(B, N, 3)`` velocities and ``(B, N)`` ages (s)
            to start from instead of the reports (a track whose recent reports were
            rejected starts from its last trusted one).
    """
    if steps < 1:
        raise ValueError(f"reachable sets need steps ≥ 1, got {steps}")
    if trusted is not None:
        position, velocity, age = trusted
    elif nav.reports is not None:
        position, velocity, age = nav.reports.position, nav.reports.velocity, nav.reports.age
        # A slot that has never had a report is parked far away: nothing to bound.
        unsent = ~nav.reports.sent
        position = np.where(unsent[..., None], nav.centres, position)
        velocity = np.where(unsent[..., None], 0.0, velocity)
        age = np.where(unsent, 0.0, age)
    else:
        position, velocity = nav.centres, nav.velocities
        age = np.zeros(nav.centres.shape[:2])
    shape = position.shape[:2]
    speed = np.broadcast_to(np.asarray(max_speed, np.float64), shape)
    accel = np.broadcast_to(np.asarray(max_acceleration, np.float64), shape)
    eps_p = np.broadcast_to(np.asarray(position_accuracy, np.float64), shape)
    eps_v = np.broadcast_to(np.asarray(velocity_accuracy, np.float64), shape)
    grow = np.broadcast_to(np.asarray(inflate, np.float64), shape[:1])[:, None]
    elapsed = np.arange(steps + 1)[:, None, None] * nav.constants.dt + age[None]  # (T+1, B, N)
    ahead = position[None] + velocity[None] * elapsed[..., None]
    fixed = np.broadcast_to(position[None], ahead.shape)
    radius_a = eps_p + eps_v * elapsed + 0.5 * accel * elapsed**2 + grow
    radius_v = eps_p + speed * elapsed + grow
    return ReachableSets(np.stack([ahead, fixed]), np.stack([radius_a, radius_v]))


def reach_gap(points: np.ndarray, sets: ReachableSets, radii: np.ndarray) -> np.ndarray:
    """``(T + 1, B, K)`` the gap from ``(T + 1, B, K, 3)`` points (``K`` candidate paths per
    UAV, one point per look-ahead step) to the nearest intruder's reachable set, less its
    protection radius ``(N,)``: a lower bound on the true gap for an intruder inside its
    envelope."""
    offset = points[None, :, :, :, None, :] - sets.centres[:, :, :, None]  # (2,T+1,B,K,N,3)
    distance = np.sqrt(np.einsum("...i,...i->...", offset, offset))
    bound = (distance - sets.radius[:, :, :, None]).max(axis=0)  # (T+1, B, K, N)
    return (bound - radii).min(axis=-1)
