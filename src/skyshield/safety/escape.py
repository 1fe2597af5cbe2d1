"""The escape recovery: a velocity commanded directly, chosen by a bands-style search.

Where no IFDS parameter triple keeps the UAV clear, the flow field cannot produce the
manoeuvre that would; the UAV itself can (up to 5 m/s, 10° of heading and of climb angle per
step, its speed changed at once). Like DAIDALUS's kinematic bands, :func:`escape_search`
tries a fixed set of velocity commands, each held over the look-ahead and flown through the
vehicle's own speed clamp and turn and climb limits
(:func:`~skyshield.envs.ifds.limit_velocity`, exactly what the simulator applies), and scores
each by its *worst-case* minimum separation: the smaller of its gap on the nominal forecast
over the escape's look-ahead (the shield's ``escape_horizon``) and its gap to the intruders'
reachable sets (:mod:`skyshield.safety.reach`) over theirs. The commands come in two tiers:

1. *the flow's pace*: directions spread evenly over the sphere (:func:`escape_directions`),
   each at ``fractions`` of the UAV's pace — the speed the flow would fly now, or the
   attractive flow's cruise speed ``C`` where that is higher (near an obstacle the flow
   slows). Of those that keep the margin it flies the one that ends nearest the
   goal — the escape turns away, it never speeds up to reach the goal sooner;
2. *the vehicle's limits*: where none of the first tier keeps the margin, the same
   directions at each of ``speeds`` (m/s, up to the vehicle's maximum): of those it flies
   the one with the largest worst-case gap.
"""

from __future__ import annotations

import functools

import numpy as np

from skyshield.envs.ifds import IFDSConstants, limit_velocity
from skyshield.safety.monitor import Forecast
from skyshield.safety.reach import ReachableSets, reach_gap


def escape_directions(directions: int = 32) -> np.ndarray:
    """``(directions, 3)`` unit vectors on a Fibonacci sphere (evenly spread,
    deterministic)."""
    if directions < 2:
        raise ValueError("escape commands need ≥ 2 directions")
    k = np.arange(directions) + 0.5
    z = 1.0 - 2.0 * k / directions
    azimuth = np.pi * (1.0 + 5.0**0.5) * k
    ring = np.sqrt(1.0 - z * z)
    return np.stack([ring * np.cos(azimuth), ring * np.sin(azimuth), z], axis=1)


def escape_commands(speeds: tuple[float, ...] = (1.0, 2.5, 5.0), directions: int = 32):
    """``(len(speeds) · directions, 3)`` velocity commands: every one of
    :func:`escape_directions` at every speed (m/s)."""
    if not speeds or min(speeds) <= 0:
        raise ValueError("escape commands need positive speeds")
    unit = escape_directions(directions)
    return np.concatenate([s * unit for s in speeds])


def fly_commands(
    position: np.ndarray,
    direction: np.ndarray,
    commands: np.ndarray,
    steps: int,
    constants: IFDSConstants,
    drift: np.ndarray | None = None,
) -> np.ndarray:
    """``(steps + 1, R, K, 3)`` the positions of ``R`` UAVs (``(R, 3)`` believed positions
    and directions of flight) each holding every one of ``K`` velocity ``commands`` (``(K,
    3)`` for all, or ``(R, K, 3)`` per UAV) through the kinematic limits; ``drift`` ``(≥
    steps, R, 3)``: a velocity added to the motion (an estimated wind)."""
    r, k = position.shape[0], commands.shape[-2]
    here = np.repeat(position, k, axis=0).T.copy()  # (3, R·K)
    heading = np.repeat(direction, k, axis=0).T.copy()
    wanted = np.broadcast_to(commands, (r, k, 3)).reshape(r * k, 3).T  # (3, R·K)
    out = np.empty((steps + 1, 3, r * k))
    out[0] = here
    for step in range(steps):
        velocity, heading = limit_velocity(wanted, heading, constants)
        if drift is not None:
            velocity = velocity + np.repeat(drift[step], k, axis=0).T
        here = here + velocity * constants.dt
        out[step + 1] = here
    return out.transpose(0, 2, 1).reshape(steps + 1, r, k, 3)


def nominal_gap(
    points: np.ndarray,
    forecast: Forecast,
    rows: np.ndarray,
    radii: np.ndarray,
    growth: float,
    dt: float,
) -> np.ndarray:
    """``(R, K)`` the smallest gap of ``(H + 1, R, K, 3)`` paths to the intruders' protection
    spheres on the nominal ``forecast`` (its spread and trusted steps as the monitor's
    rollout uses them), over look-ahead steps ``1 … H``."""
    horizon = points.shape[0] - 1
    centres = forecast.centres[1 : horizon + 1, rows]  # (H, R, N, 3)
    offset = points[1:, :, :, None, :] - centres[:, :, None]
    gap = np.sqrt(np.einsum("...i,...i->...", offset, offset)) - radii  # (H, R, K, N)
    look = np.arange(1, horizon + 1)
    gap -= (growth * look * dt)[:, None, None, None]
    if forecast.spread is not None:
        gap -= forecast.spread[1 : horizon + 1, rows][:, :, None]
    if forecast.steps is not None:
        beyond = look[:, None, None] > forecast.steps[rows][None]  # (H, R, N)
        gap = np.where(beyond[:, :, None], np.inf, gap)
    return gap.min(axis=(0, 3))


def held_gaps(
    position: np.ndarray,
    direction: np.ndarray,
    commands: np.ndarray,
    goal: np.ndarray,
    forecast: Forecast,
    rows: np.ndarray,
    radii: np.ndarray,
    horizon: int,
    constants: IFDSConstants,
    reach: ReachableSets | None = None,
    growth: float = 0.0,
    drift: np.ndarray | None = None,
    compiled: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """``(R, K)`` the worst-case gap of each of ``rows`` holding each of its ``(R, K, 3)``
    velocity ``commands`` (module docstring), and ``(R, K)`` its distance to the goal after
    ``horizon`` steps; ``compiled``: the kernel of
    :func:`~skyshield.envs.ifds_jit.held_command_gaps`, else the NumPy reference (the same
    to rounding)."""
    r, k = commands.shape[:2]
    wind = None if drift is None else drift[:horizon, rows]
    sets = None
    if reach is not None:
        sets = ReachableSets(
            reach.centres[:, : reach.steps + 1, rows], reach.radius[:, : reach.steps + 1, rows]
        )
    if compiled:
        from skyshield.envs.ifds_jit import held_command_gaps

        steps = forecast.steps
        worst, remaining = held_command_gaps(
            np.repeat(position, k, axis=0),
            np.repeat(direction, k, axis=0),
            commands.reshape(r * k, 3),
            np.repeat(np.arange(r), k),
            goal,
            forecast.centres[: horizon + 1, rows],
            radii,
            constants,
            spread=None if forecast.spread is None else forecast.spread[: horizon + 1, rows],
            trusted=None if steps is None else np.minimum(steps[rows], horizon),
            growth=growth,
            drift=wind,
            reach=None if sets is None else (sets.centres, sets.radius),
        )
        return worst.reshape(r, k), remaining.reshape(r, k)
    points = fly_commands(position, direction, commands, horizon, constants, wind)
    worst = nominal_gap(points, forecast, rows, radii, growth, constants.dt)
    if sets is not None:
        worst = np.minimum(
            worst, reach_gap(points[1 : sets.steps + 1], _from(sets, 1), radii).min(0)
        )
    return worst, np.linalg.norm(points[-1] - goal, axis=-1)


def escape_search(
    position: np.ndarray,
    direction: np.ndarray,
    pace: np.ndarray,
    goal: np.ndarray,
    directions: np.ndarray,
    fractions: tuple[float, ...],
    speeds: tuple[float, ...],
    forecast: Forecast,
    rows: np.ndarray,
    radii: np.ndarray,
    horizon: int,
    margin: float,
    constants: IFDSConstants,
    reach: ReachableSets | None = None,
    growth: float = 0.0,
    drift: np.ndarray | None = None,
    compiled: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``rows`` (believed ``(R, 3)`` position and direction, and ``(R,)`` the
    speed the flow would fly now): the velocity command to fly and its worst-case gap
    (module docstring; ``directions`` ``(D, 3)`` unit vectors). The second tier is scored
    only for the rows the first leaves without a command that keeps the margin.

    Returns:
        ``(R, 3)`` the chosen commands and ``(R,)`` their worst-case gaps.
    """
    rows = np.asarray(rows)
    score = functools.partial(
        held_gaps,
        goal=goal,
        forecast=forecast,
        radii=radii,
        horizon=horizon,
        constants=constants,
        reach=reach,
        growth=growth,
        drift=drift,
        compiled=compiled,
    )
    pace = np.maximum(pace, constants.attraction)
    paced = pace[:, None, None] * np.concatenate([f * directions for f in fractions])
    worst, remaining = score(position, direction, paced, rows=rows)
    safe = worst >= margin
    index = np.arange(rows.size)
    # Rows with a safe command: the one nearest the goal; the others (trapped), for now,
    # the first tier's largest worst-case gap.
    pick = np.where(
        safe.any(axis=1), np.where(safe, -remaining, -np.inf).argmax(axis=1), worst.argmax(axis=1)
    )
    chosen, gaps = paced[index, pick], worst[index, pick]
    trapped = np.flatnonzero(~safe.any(axis=1))
    if trapped.size:
        limits = np.concatenate([s * directions for s in speeds])
        limits = np.broadcast_to(limits, (trapped.size, *limits.shape))
        tier, _ = score(position[trapped], direction[trapped], limits, rows=rows[trapped])
        best = tier.argmax(axis=1)
        wider = tier[np.arange(trapped.size), best] > gaps[trapped]
        chosen[trapped[wider]] = limits[np.flatnonzero(wider), best[wider]]
        gaps[trapped[wider]] = tier[np.flatnonzero(wider), best[wider]]
    return chosen, gaps


def _from(sets: ReachableSets, first: int) -> ReachableSets:
    return ReachableSets(sets.centres[:, first:], sets.radius[:, first:])
