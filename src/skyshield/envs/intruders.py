"""Intruder behaviour: one batched protocol for how the obstacles of a world move.

The simulator asks a :class:`Traffic` for the true motion of the ``N`` intruders of each of
its ``B`` episodes (component-first ``(3, N, B)`` arrays, as the IFDS kernel reads them):

* ``bind(num_envs, dt)`` once, before the first reset;
* ``reset(idx, rngs)`` when the episodes ``idx`` start, drawing what it draws from each
  episode's own generator ``rngs[i]`` (the simulator draws the UAV's start offset after it);
* ``advance(clock)`` once per step with the ``(B,)`` clocks after the step; it returns the
  ``(3, N, B)`` centres and velocities there;
* ``centres``, ``velocities``: the current state (valid after a reset);
* ``end_step``: ``(B,)`` the step at which each episode ends at the latest (an encounter ends
  a few seconds after its closest approach), or None (the scenario's ``max_steps``);
* ``draw``: ``(B,)`` an integer naming what each episode drew (the path set index for the
  path library), reported as ``path_set`` in the episode results.

Two implementations ship: :class:`PathTraffic`, the scenario's analytic path library (the
paper's world, and the default), and the encounter model's tabulated trajectories
(:class:`~skyshield.envs.encounters.EncounterTraffic`: straight crossers, manoeuvring and
randomly accelerating intruders). A user brings their own traffic by implementing the
protocol and passing it as ``traffic=`` to ``DeconflictionSim``, the environments or
:func:`~skyshield.rollout.rollout`; :class:`TabulatedTraffic` is the easiest base (fill each
episode's whole trajectory at reset).

Every intruder class of the encounter model declares an :class:`Envelope`; its generator
never leaves it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from skyshield.envs.paths import PathState
from skyshield.errors import ConfigError


@runtime_checkable
class Traffic(Protocol):
    """The true motion of a batch's intruders (see the module docstring)."""

    @property
    def num_intruders(self) -> int: ...

    @property
    def centres(self) -> np.ndarray: ...

    @property
    def velocities(self) -> np.ndarray: ...

    @property
    def end_step(self) -> np.ndarray | None: ...

    @property
    def draw(self) -> np.ndarray: ...

    def bind(self, num_envs: int, dt: float) -> None: ...

    def reset(self, idx: np.ndarray, rngs: Sequence[np.random.Generator]) -> None: ...

    def advance(self, clock: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class Envelope:
    """An intruder class's performance envelope: what it can fly, and what a guarantee that
    bounds its reachable set may assume.

    Attributes:
        max_speed: largest speed (m/s).
        max_acceleration: largest magnitude of the acceleration (m/s²), velocity differenced
            over one step.
        max_turn_rate: largest rate of change of the direction of flight (deg/s), measured
            where the speed is at least :data:`TURN_RATE_MIN_SPEED` (a hovering rotorcraft
            may point anywhere).
    """

    max_speed: float = 4.0
    max_acceleration: float = 2.0
    max_turn_rate: float = 30.0

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_acceleration", "max_turn_rate"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"envelope.{name}: must be a number, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"envelope.{name}: must be finite and > 0, got {value!r}")

    def check(self, velocities: np.ndarray, dt: float, tolerance: float = 1e-9) -> None:
        """Raise ``ValueError`` if ``(..., T, 3)`` velocity tables leave the envelope."""
        report = envelope_report(velocities, dt)
        if report["speed"] > self.max_speed + tolerance:
            raise ValueError(f"speed {report['speed']:.6g} m/s above {self.max_speed:g}")
        if report["acceleration"] > self.max_acceleration + tolerance:
            raise ValueError(
                f"acceleration {report['acceleration']:.6g} m/s² above {self.max_acceleration:g}"
            )
        if report["turn_rate"] > self.max_turn_rate + 1e-6:
            raise ValueError(
                f"turn rate {report['turn_rate']:.6g} deg/s above {self.max_turn_rate:g}"
            )


#: Speed (m/s) below which the direction of flight, and so the turn rate, is not measured.
TURN_RATE_MIN_SPEED = 0.1


def envelope_report(velocities: np.ndarray, dt: float) -> dict[str, float]:
    """The largest speed, acceleration and turn rate (deg/s) of ``(..., T, 3)`` velocity
    tables sampled every ``dt`` seconds."""
    v = np.asarray(velocities, dtype=np.float64)
    speed = np.linalg.norm(v, axis=-1)
    accel = np.linalg.norm(np.diff(v, axis=-2), axis=-1) / dt
    a, b = v[..., :-1, :], v[..., 1:, :]
    na, nb = speed[..., :-1], speed[..., 1:]
    moving = (na >= TURN_RATE_MIN_SPEED) & (nb >= TURN_RATE_MIN_SPEED)
    cos = np.einsum("...i,...i->...", a, b) / np.maximum(na * nb, 1e-300)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) / dt
    return {
        "speed": float(speed.max(initial=0.0)),
        "acceleration": float(accel.max(initial=0.0)),
        "turn_rate": float(np.where(moving, angle, 0.0).max(initial=0.0)),
    }


class PathTraffic:
    """The scenario's analytic path library (:mod:`skyshield.envs.paths`): each episode draws
    one of the scenario's path sets, ``rngs[i].integers(S)`` (the paper's world)."""

    end_step: np.ndarray | None = None

    def __init__(self, path_array: np.ndarray) -> None:
        self.path_array = np.asarray(path_array, dtype=np.float64)  # (S, N, P)
        self.num_intruders = int(self.path_array.shape[1])
        self.bind(1, 0.1)

    def bind(self, num_envs: int, dt: float) -> None:
        params = np.zeros((self.path_array.shape[-1], self.num_intruders, num_envs))
        self._paths = PathState(params, dt)
        self.draw = np.zeros(num_envs, dtype=np.int64)

    @property
    def centres(self) -> np.ndarray:
        return self._paths.centres

    @property
    def velocities(self) -> np.ndarray:
        return self._paths.velocities

    def reset(
        self,
        idx: np.ndarray,
        rngs: Sequence[np.random.Generator],
        path_set: int | np.ndarray | None = None,
    ) -> None:
        """Draw each episode's path set (``path_set``, scalar or ``(B,)``, overrides the draw
        after it is made, so the streams stay aligned)."""
        num_sets = self.path_array.shape[0]
        drawn = np.array([rngs[int(i)].integers(num_sets) for i in idx], dtype=np.int64)
        if path_set is not None:
            drawn[:] = np.broadcast_to(np.asarray(path_set), (self.draw.size,))[idx]
            if np.any((drawn < 0) | (drawn >= num_sets)):
                raise ValueError(f"path_set must be in [0, {num_sets}), got {path_set}")
        self.draw[idx] = drawn
        self._paths.reset(idx, self.path_array[drawn].transpose(2, 1, 0))

    def advance(self, clock: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._paths.advance(clock)


class TabulatedTraffic:
    """Traffic whose every episode's trajectory is filled in whole at its reset.

    A subclass implements :meth:`fill`, which returns for the starting episodes ``(K, N,
    T + 1, 3)`` positions and velocities at steps ``0 … T`` and ``(K,)`` end steps; the
    table is read by step index, and an episode flown past its table holds its intruders'
    last velocity (straight on).

    Args:
        num_intruders: ``N``, the slots of the world (unused slots are parked far away by
            the subclass).
        max_steps: ``T``, the length of every table.
    """

    def __init__(self, num_intruders: int, max_steps: int) -> None:
        self.num_intruders = int(num_intruders)
        self.max_steps = int(max_steps)
        self.bind(1, 0.1)

    def bind(self, num_envs: int, dt: float) -> None:
        n, t = self.num_intruders, self.max_steps
        self.dt = float(dt)
        self.positions = np.zeros((num_envs, n, t + 1, 3))
        self.table_velocities = np.zeros((num_envs, n, t + 1, 3))
        self.end_step = np.full(num_envs, t, dtype=np.int64)
        self.draw = np.zeros(num_envs, dtype=np.int64)
        self.centres = np.zeros((3, n, num_envs))
        self.velocities = np.zeros((3, n, num_envs))

    def fill(
        self, idx: np.ndarray, rngs: Sequence[np.random.Generator]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def reset(self, idx: np.ndarray, rngs: Sequence[np.random.Generator]) -> None:
        positions, velocities, end = self.fill(idx, rngs)
        self.positions[idx], self.table_velocities[idx] = positions, velocities
        self.end_step[idx] = np.minimum(end, self.max_steps)
        self.centres[..., idx] = positions[:, :, 0].transpose(2, 1, 0)
        self.velocities[..., idx] = velocities[:, :, 0].transpose(2, 1, 0)

    def advance(self, clock: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        step = np.rint(np.asarray(clock) / self.dt).astype(np.int64)
        k = np.minimum(step, self.max_steps)
        envs = np.arange(k.size)
        position = self.positions[envs, :, k]  # (B, N, 3)
        velocity = self.table_velocities[envs, :, k]
        beyond = (step - k) * self.dt
        if beyond.any():
            position = position + velocity * beyond[:, None, None]
        self.centres = np.ascontiguousarray(position.transpose(2, 1, 0))
        self.velocities = np.ascontiguousarray(velocity.transpose(2, 1, 0))
        return self.centres, self.velocities
