"""Analytic obstacle trajectories (docs/environment.md).

Every trajectory of the library, and every user path, is one parametric family evaluated in
a single batched call:

    τ(t)    = t              if t ≤ T_r,  else 2 T_r − t        (direction reverses at T_r)
    O(t)    = c + v τ + a ⊙ cos(ω ⊙ τ + φ)
    V(t)    = dO/dt = τ'(t) · (v − a ⊙ ω ⊙ sin(ω ⊙ τ + φ))

with ``c, v, a, ω, φ`` three-vectors and ``T_r`` a scalar (``inf`` for no reversal). The
velocity is the analytic derivative, never a finite difference. A straight-line crossing
is ``c = start, v = velocity, a = 0``; a static obstacle has ``v = a = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from skyshield.envs import ifds_jit

#: Number of floats that describe one path: c, v, a, ω, φ (3 each) and T_r.
PATH_PARAM_SIZE = 16


@dataclass(frozen=True)
class HarmonicPath:
    """One obstacle trajectory ``c + v τ + a ⊙ cos(ω ⊙ τ + φ)`` (see module docstring)."""

    centre: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    frequency: tuple[float, float, float] = (0.0, 0.0, 0.0)
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)
    reverse_at: float = math.inf
    name: str = field(default="", compare=False)

    def as_array(self) -> np.ndarray:
        """The ``PATH_PARAM_SIZE`` floats that the batched evaluator reads."""
        return np.array(
            [
                *self.centre,
                *self.velocity,
                *self.amplitude,
                *self.frequency,
                *self.phase,
                self.reverse_at,
            ],
            dtype=np.float64,
        )

    @classmethod
    def line(cls, start, velocity, name: str = "line") -> HarmonicPath:
        """A straight-line crossing from ``start`` with constant ``velocity``."""
        return cls(centre=tuple(start), velocity=tuple(velocity), name=name)

    @classmethod
    def static(cls, centre, name: str = "static") -> HarmonicPath:
        """An obstacle that does not move."""
        return cls(centre=tuple(centre), name=name)


_HALF_PI = math.pi / 2.0

#: The analytic path library of earlier IFDS+DRL work on this setting (docs/environment.md),
#: numbered 1–8 as there. ``sin x`` is written ``cos(x − π/2)``.
PATH_LIBRARY: dict[int, HarmonicPath] = {
    1: HarmonicPath(
        (5, 5, 5), amplitude=(2, 2, 0), frequency=(1, 1, 0), phase=(0, -_HALF_PI, 0), name="circle"
    ),
    2: HarmonicPath(
        (9, 9, 5.5),
        velocity=(-0.5, -0.5, 0),
        amplitude=(0, 0, 1),
        frequency=(0, 0, 2),
        phase=(0, 0, -_HALF_PI),
        name="diagonal-wave",
    ),
    3: HarmonicPath(
        (5, 10, 5.5),
        velocity=(0, -1, 0),
        amplitude=(0, 0, 1),
        frequency=(0, 0, 2),
        phase=(0, 0, -_HALF_PI),
        name="crossing-wave",
    ),
    4: HarmonicPath(
        (6, 6, 5),
        amplitude=(3, 3, 1),
        frequency=(0.5, 0.5, 2),
        phase=(0, -_HALF_PI, -_HALF_PI),
        name="wide-orbit",
    ),
    5: HarmonicPath(
        (5, 8, 5),
        amplitude=(3, 3, 1),
        frequency=(0.5, 0.5, 0.5),
        phase=(-_HALF_PI, 0, -_HALF_PI),
        name="high-orbit",
    ),
    6: HarmonicPath(
        (5, 6, 5),
        amplitude=(3, 1, 1),
        frequency=(0.5, 0.5, 0.5),
        phase=(-_HALF_PI, 0, -_HALF_PI),
        name="ellipse",
    ),
    7: HarmonicPath((10, 10, 5), velocity=(-1, -1, 0), name="head-on"),
    # (3,10,5) + 5 (sin(π/2 + 0.3t), cos(π/2 + 0.3t), 0) = (3,10,5) + 5 (cos 0.3t, −sin 0.3t, 0)
    8: HarmonicPath(
        (3, 10, 5),
        amplitude=(5, 5, 0),
        frequency=(0.3, 0.3, 0),
        phase=(0, _HALF_PI, 0),
        reverse_at=8.0,
        name="reversing-arc",
    ),
}


def stack_paths(paths: list[HarmonicPath]) -> np.ndarray:
    """``(len(paths), PATH_PARAM_SIZE)`` parameter array for ``evaluate_paths``."""
    return np.stack([p.as_array() for p in paths])


def evaluate_paths(params: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities of a batch of obstacles at per-env times, in closed form.

    Args:
        params: ``(PATH_PARAM_SIZE, N, B)`` path parameters (component-first).
        t: ``(B,)`` obstacle clocks.

    Returns:
        ``(3, N, B)`` centres and ``(3, N, B)`` velocities.
    """
    centre, velocity, amplitude = params[0:3], params[3:6], params[6:9]
    frequency, phase, reverse_at = params[9:12], params[12:15], params[15]
    forward = t <= reverse_at  # (N, B)
    tau = np.where(forward, t, 2.0 * reverse_at - t)
    angle = frequency * tau + phase
    position = centre + velocity * tau + amplitude * np.cos(angle)
    rate = np.where(forward, 1.0, -1.0) * (velocity - amplitude * frequency * np.sin(angle))
    return position, rate


class PathState:
    """Obstacle trajectories of a batch advanced step by step without trigonometric calls.

    Each step rotates the stored ``(cos, sin)`` of the phase ``ω τ + φ`` by ``±ω ΔT``
    (angle addition), which is exact up to rounding (drift ≈ 1e-15 per step) and an order of
    magnitude cheaper than evaluating cos and sin anew. Episodes that start, or whose clock
    crosses a reversal time ``T_r`` inside a step, get their phase in closed form;
    :func:`evaluate_paths` stays the reference the tests compare against.

    Args:
        params: ``(PATH_PARAM_SIZE, N, B)`` path parameters; rows are replaced on ``reset``.
        dt: the step ΔT.
    """

    def __init__(self, params: np.ndarray, dt: float) -> None:
        self.params = params
        self.dt = dt
        shape = params[0:3].shape
        self.clock = np.zeros(shape[2])
        self._cos, self._sin = np.ones(shape), np.zeros(shape)
        self._rot_cos, self._rot_sin = np.ones(shape), np.zeros(shape)
        self._amp_freq = np.zeros(shape)
        self.centres, self.velocities = np.zeros(shape), np.zeros(shape)

    def reset(self, idx: np.ndarray, params: np.ndarray) -> None:
        """Start the episodes ``idx`` at clock 0 with ``params`` of shape ``(P, N, len(idx))``."""
        self.params[:, :, idx] = params
        self.clock[idx] = 0.0
        angle = params[12:15]  # phase φ at τ = 0
        self._cos[:, :, idx], self._sin[:, :, idx] = np.cos(angle), np.sin(angle)
        step = params[9:12] * self.dt
        self._rot_cos[:, :, idx], self._rot_sin[:, :, idx] = np.cos(step), np.sin(step)
        self._amp_freq[:, :, idx] = params[6:9] * params[9:12]
        self._assemble(idx)

    def advance(self, clock: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move every episode to ``clock`` (one step ΔT later) and return centres, velocities."""
        previous, self.clock = self.clock, clock
        reverse_at = self.params[15]
        if ifds_jit.enabled():  # the rotation and the assembly below, in one compiled call
            crossing = ifds_jit.advance_paths(
                self.params,
                clock,
                previous,
                self._cos,
                self._sin,
                self._rot_cos,
                self._rot_sin,
                self._amp_freq,
                self.centres,
                self.velocities,
            )
        else:
            forward = clock <= reverse_at  # (N, B)
            slope = np.where(forward, 1.0, -1.0)
            rot_sin = self._rot_sin * slope
            cos = self._cos * self._rot_cos - self._sin * rot_sin
            self._sin = self._sin * self._rot_cos + self._cos * rot_sin
            self._cos = cos
            self._assemble(slice(None), slope)
            crossing = (previous <= reverse_at) & ~forward
        if crossing.any():  # the reversal falls inside this step: closed form
            n, b = np.nonzero(crossing)
            angle = self._phase_angle(n, b)
            self._cos[:, n, b], self._sin[:, n, b] = np.cos(angle), np.sin(angle)
            columns = np.unique(b)
            slope = np.where(clock[columns] <= reverse_at[:, columns], 1.0, -1.0)
            self._assemble(columns, slope)
        return self.centres, self.velocities

    def _tau(self, reverse_at: np.ndarray, clock: np.ndarray) -> np.ndarray:
        return np.where(clock <= reverse_at, clock, 2.0 * reverse_at - clock)

    def _phase_angle(self, n: np.ndarray, b: np.ndarray) -> np.ndarray:
        p = self.params[:, n, b]
        return p[9:12] * self._tau(p[15], self.clock[b]) + p[12:15]

    def _assemble(self, idx, slope: np.ndarray | float = 1.0) -> None:
        p = self.params[:, :, idx]
        tau = self._tau(p[15], self.clock[idx])
        amplitude = p[6:9]
        self.centres[:, :, idx] = p[0:3] + p[3:6] * tau + amplitude * self._cos[:, :, idx]
        rate = p[3:6] - self._amp_freq[:, :, idx] * self._sin[:, :, idx]
        self.velocities[:, :, idx] = slope * rate
