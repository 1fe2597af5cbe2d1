"""A straightforward one-UAV implementation of the same equations, written for clarity.

It builds each disturbance matrix M_n of eq A7 as a 3 × 3 matrix, loops over obstacles in
Python, evaluates the paths in closed form with ``math``, and applies the kinematic limits
with angles (``atan2``). It is deliberately independent of the batched kernel in
:mod:`skyshield.envs.ifds`, so that the tests can check one against the other, and it is
the per-step baseline of ``benchmarks/env_throughput.py``. Ellipsoidal obstacles only.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np

from skyshield.envs.ifds import (
    DISTANCE_FLOOR,
    GAMMA_GAP_FLOOR,
    LOG_RHO_FLOOR,
    POWER_LOG_CLIP,
    IFDSConstants,
)
from skyshield.envs.scenarios import Scenario
from skyshield.envs.simulator import OBS_BOUND, RewardParams, action_to_params


def _power(gamma: float, exponent: float) -> float:
    """``|Γ|^exponent`` with the kernel's guard: the logarithm is clipped to ±POWER_LOG_CLIP."""
    return math.exp(max(-POWER_LOG_CLIP, min(POWER_LOG_CLIP, math.log(abs(gamma)) * exponent)))


def path_point(params: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre and velocity of one path (the 16 floats of ``HarmonicPath.as_array``) at ``t``."""
    c, v, a, w, phi, reverse_at = (
        params[0:3],
        params[3:6],
        params[6:9],
        params[9:12],
        params[12:15],
        params[15],
    )
    tau, slope = (t, 1.0) if t <= reverse_at else (2.0 * reverse_at - t, -1.0)
    centre = np.array([c[j] + v[j] * tau + a[j] * math.cos(w[j] * tau + phi[j]) for j in range(3)])
    velocity = np.array(
        [slope * (v[j] - a[j] * w[j] * math.sin(w[j] * tau + phi[j])) for j in range(3)]
    )
    return centre, velocity


class ReferenceDeconfliction:
    """One episode of the deconfliction env, one step at a time (see module docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        constants: IFDSConstants | None = None,
        reward: RewardParams | None = None,
    ) -> None:
        if not np.all(scenario.exponents == 1.0):
            raise ValueError("the reference implementation handles ellipsoids only")
        self.scenario = scenario
        self.c = constants or IFDSConstants()
        self.r = reward or RewardParams()
        self.goal = np.asarray(scenario.goal, dtype=np.float64)

    def reset(self, start: np.ndarray, path_set: int) -> np.ndarray:
        self.position = np.asarray(start, dtype=np.float64).copy()
        heading = self.goal - self.position
        self.direction = heading / np.linalg.norm(heading)
        self.paths = self.scenario.path_array[path_set]
        self.steps = 0
        self.clock = 0.0
        return self.observe()

    def obstacles(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [path_point(p, self.clock) for p in self.paths]

    def velocity(self, rho0: float, sigma0: float, theta: float) -> np.ndarray:
        """ū of eq 2 at the current position (eqs 1, A1–A9)."""
        c, P, goal = self.c, self.position, self.goal
        goal_distance = cast(float, np.linalg.norm(P - goal))  # np.float64 at run time
        u = -c.attraction * (P - goal) / goal_distance
        obstacles = self.obstacles()
        gammas, grads, surfaces = [], [], []
        for (centre, _), axes in zip(obstacles, self.scenario.axes, strict=True):
            d = (P - centre) / axes
            gammas.append(float(d @ d))
            grads.append(2.0 * d / axes)
            r = cast(float, np.linalg.norm(P - centre))
            surfaces.append(r - r / math.sqrt(gammas[-1]))
        n_obs = len(obstacles)
        gaps = [max(g - 1.0, GAMMA_GAP_FLOOR) for g in gammas]
        weights = []
        for n in range(n_obs):  # eq A3
            w = 1.0
            for i in range(n_obs):
                if i != n:
                    w *= gaps[i] / (gaps[i] + gaps[n])
            weights.append(w)
        total = sum(weights)
        weights = [w / total for w in weights]
        M = np.zeros((3, 3))
        v_obs = np.zeros(3)
        for n, (_, velocity) in enumerate(obstacles):
            gamma, t, surface = gammas[n], grads[n], surfaces[n]
            v_obs += weights[n] * math.exp(-gamma / c.upsilon) * velocity  # eq A9
            factor = math.exp(
                max(
                    LOG_RHO_FLOOR,
                    1.0 - 1.0 / (max(goal_distance, DISTANCE_FLOOR) * max(surface, DISTANCE_FLOOR)),
                )
            )
            rho, sigma = rho0 * factor, sigma0 * factor  # eq A8
            h1 = np.array([t[1], -t[0], 0.0])
            if np.linalg.norm(h1) == 0.0:
                h1 = np.array([1.0, 0.0, 0.0])
                h2 = np.cross(t / np.linalg.norm(t), h1)
            else:
                h2 = np.array([t[0] * t[2], t[1] * t[2], -(t[0] ** 2) - t[1] ** 2])  # eq A5
            h1, h2 = h1 / np.linalg.norm(h1), h2 / np.linalg.norm(h2)
            h = math.cos(theta) * h1 + math.sin(theta) * h2  # eq A6
            tt = float(t @ t)
            M_n = (
                np.eye(3)
                - np.outer(t, t) / (_power(gamma, 1.0 / rho) * tt)
                + np.outer(h, t) / (_power(gamma, 1.0 / sigma) * np.linalg.norm(h) * math.sqrt(tt))
            )  # eq A7
            M += weights[n] * M_n  # eq A2
        return M @ (u - v_obs) + v_obs  # eq 2

    def limit(self, v: np.ndarray) -> np.ndarray:
        """Speed clamp and heading/climb-rate limits, with angles."""
        c = self.c
        speed = min(float(np.linalg.norm(v)), c.max_speed)
        if not c.kinematic_limits:
            self.direction = v / np.linalg.norm(v)
            return self.direction * speed
        psi0 = math.atan2(self.direction[1], self.direction[0])
        gam0 = math.atan2(self.direction[2], math.hypot(self.direction[0], self.direction[1]))
        psi1 = math.atan2(v[1], v[0])
        gam1 = math.atan2(v[2], math.hypot(v[0], v[1]))
        step = math.radians(c.max_turn_deg)
        turn = (psi1 - psi0 + math.pi) % (2.0 * math.pi) - math.pi
        psi = psi0 + max(-step, min(step, turn))
        gam = gam0 + max(-step, min(step, gam1 - gam0))
        gam = max(math.radians(c.min_climb_deg), min(math.radians(min(c.max_climb_deg, 90)), gam))
        self.direction = np.array(
            [math.cos(gam) * math.cos(psi), math.cos(gam) * math.sin(psi), math.sin(gam)]
        )
        return self.direction * speed

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        rho0, sigma0, theta = action_to_params(np.asarray(action, dtype=np.float64))
        v = self.limit(self.velocity(rho0, sigma0, theta))
        self.position = self.position + v * self.c.dt  # eq 3
        self.steps += 1
        self.clock = self.steps * self.c.dt
        return self.observe(), self.reward(), self.reached(), self.steps >= self.scenario.max_steps

    def reached(self) -> bool:
        return bool(np.linalg.norm(self.position - self.goal) <= self.scenario.goal_tolerance)

    def reward(self) -> float:
        """Eqs 5–8 as docs/environment.md states them."""
        r, radii = self.r, self.scenario.protection_radii
        gaps = [
            np.linalg.norm(self.position - centre) - radii[n]
            for n, (centre, _) in enumerate(self.obstacles())
        ]
        n = int(np.argmin(gaps))
        d, R = gaps[n] + radii[n], radii[n]
        if d <= R:
            return r.collision_weight * ((d - R) / R - 1.0)
        distance = np.linalg.norm(self.position - self.goal)
        value = -distance / self.scenario.nominal_goal_distance
        if self.reached():
            value += r.goal_bonus
        value *= r.distance_weight
        if d < R + r.threat_margin:
            outer = R + r.threat_margin
            value += r.threat_weight * ((d - outer) / outer - r.threat_offset)
        return float(value)

    def observe(self) -> np.ndarray:
        obstacles = self.obstacles()
        surfaces = []
        for (centre, _), axes in zip(obstacles, self.scenario.axes, strict=True):
            gamma = float((((self.position - centre) / axes) ** 2).sum())
            rr = np.linalg.norm(self.position - centre)
            surfaces.append(rr - rr / math.sqrt(gamma))
        centre, velocity = obstacles[int(np.argmin(surfaces))]
        obs = np.concatenate([self.goal - self.position, centre - self.position, velocity])
        return np.clip(obs, -OBS_BOUND, OBS_BOUND).astype(np.float32)
