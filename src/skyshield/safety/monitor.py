"""The safety monitor: the separation a choice of IFDS parameters would give, predicted.

:func:`predict_clearance` rolls the project's own IFDS kernel (eqs 1–3 and the kinematic
limits, :mod:`skyshield.envs.ifds`) forward ``horizon`` steps from the believed position and
direction of flight, with the intruders extrapolated at constant velocity from their latest
reports, for each candidate action of each UAV, all in one batch (optionally with constant
accelerations estimated from successive reports, for intruders that turn). It returns the smallest
predicted gap ``|P − O_n| − R_n`` to any protection sphere over the horizon — the quantity
the conflict metrics score, on the believed world instead of the true one.

The prediction is exact when the believed position is the true one and the intruders do
move in straight lines (tested against the simulator); otherwise its error is that of the
extrapolation, which is why the shield adds a margin.
"""

from __future__ import annotations

import numpy as np

from skyshield.envs.ifds import ifds_velocity, limit_velocity
from skyshield.envs.simulator import ACT_DIM, NavigationData, action_to_params


def predict_clearance(
    nav: NavigationData,
    actions: np.ndarray,
    horizon: int,
    rows: np.ndarray | None = None,
    accelerations: np.ndarray | None = None,
    growth: float = 0.0,
    backup: np.ndarray | None = None,
    commit: int = 1,
) -> np.ndarray:
    """Predicted minimum gap to any protection sphere over ``horizon`` steps.

    Args:
        nav: the navigation data of ``B`` UAVs.
        actions: ``(B', C, 3)`` candidate actions in [−1, 1] per UAV (``B'`` = ``len(rows)``).
        horizon: steps to predict (≥ 1).
        rows: the UAVs of ``nav`` the candidates belong to (default: all ``B``).
        accelerations: ``(B, N, 3)`` intruder accelerations estimated from successive
            reports (default: none, straight lines at the reported velocity).
        growth: metres per second of look-ahead subtracted from each predicted gap: the
            extrapolation's error grows with the horizon, so later steps need more room.
        backup: ``(3,)`` an action flown after the first ``commit`` steps (Simplex's
            recoverability check: is the candidate safe *and* does the verified backup still
            keep the UAV clear after it?). None: the candidate for the whole horizon.

    Returns:
        ``(B', C)`` the smallest predicted ``|P − O_n| − R_n − growth · t`` over the
        horizon (metres; ``t`` the look-ahead time of the step).
    """
    rows = np.arange(nav.position.shape[0]) if rows is None else np.asarray(rows)
    actions = np.asarray(actions, dtype=np.float64)
    b, c = actions.shape[0], actions.shape[1]
    if actions.shape != (rows.size, c, ACT_DIM) or horizon < 1:
        raise ValueError(f"actions must be ({rows.size}, C, {ACT_DIM}) and horizon ≥ 1")
    k = b * c
    # Columns are (UAV, candidate) pairs, component-first as the kernel wants them.
    position = np.repeat(nav.position[rows], c, axis=0).T.copy()  # (3, K)
    direction = np.repeat(nav.direction[rows], c, axis=0).T.copy()
    centres = np.repeat(nav.centres[rows], c, axis=0).transpose(2, 1, 0).copy()  # (3, N, K)
    velocities = np.repeat(nav.velocities[rows], c, axis=0).transpose(2, 1, 0).copy()
    rho0, sigma0, theta = action_to_params(actions.reshape(k, ACT_DIM)).T
    after = None
    if backup is not None:
        after = action_to_params(np.asarray(backup, dtype=np.float64).reshape(1, ACT_DIM))[0]
    goal = nav.goal[:, None]
    radii = nav.radii[:, None]
    constants = nav.constants
    dt = constants.dt
    accel = (
        np.zeros_like(velocities)
        if accelerations is None
        else np.repeat(np.asarray(accelerations)[rows], c, axis=0).transpose(2, 1, 0)
    )
    lowest = np.full(k, np.inf)
    for step in range(1, horizon + 1):
        if after is not None and step == commit + 1:
            rho0, sigma0, theta = (np.full(k, v) for v in after)
        commanded = ifds_velocity(
            position,
            goal,
            centres,
            velocities,
            nav.axes,
            nav.exponents,
            rho0,
            sigma0,
            theta,
            constants,
        )
        velocity, direction = limit_velocity(commanded, direction, constants)
        position = position + velocity * dt
        centres = centres + velocities * dt + 0.5 * accel * dt * dt
        velocities = velocities + accel * dt
        offset = position[:, None, :] - centres
        gap = np.sqrt(np.einsum("inb,inb->nb", offset, offset)) - radii
        np.minimum(lowest, gap.min(axis=0) - growth * step * dt, out=lowest)
    return lowest.reshape(b, c)
