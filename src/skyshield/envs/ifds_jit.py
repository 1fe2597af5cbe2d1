"""The IFDS flow rolled forward, compiled: the run-time monitor's hot loop (Numba).

:func:`clearance_rollout` flies ``K`` independent columns (a UAV and one candidate action)
``H`` steps through the flow of eqs 1–3 and the kinematic limits, against intruders whose
motion is given per look-ahead step, and returns each column's smallest gap to a protection
sphere. It is the same arithmetic as :func:`~skyshield.envs.ifds.ifds_velocity` and
:func:`~skyshield.envs.ifds.limit_velocity` — eq by eq, with the same numerical guards
(module docstring of :mod:`skyshield.envs.ifds`) — written one column at a time so that a
horizon of 80 steps is one call instead of 80 × ~60 small NumPy operations. The NumPy kernel
stays the reference: ``tests/test_safety.py`` checks this one against it.

The transcendentals are float64 here (the reference evaluates them in float32 to vectorise
them), so the two agree to about 1e-7 relative per step, far below any physical effect. The
loop is serial (one thread): the evaluation already runs one process per core.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from skyshield.envs.ifds import (
    _F32_LOG_RANGE,
    _TINY,
    DISTANCE_FLOOR,
    GAMMA_FLOOR,
    GAMMA_GAP_FLOOR,
    LOG_RHO_FLOOR,
    POWER_LOG_CLIP,
    IFDSConstants,
)

_LOG_LOW, _LOG_HIGH = _F32_LOG_RANGE


@njit(cache=True, nogil=True)
def _surface_distance(ox, oy, oz, axes, two_p, gamma, radius, ellipsoid):
    """:func:`~skyshield.envs.ifds.radial_surface_distance` for one obstacle (``axes``,
    ``two_p``: its three semi-axes and doubled exponents)."""
    if ellipsoid:
        return radius - radius / math.sqrt(max(gamma, GAMMA_FLOOR))
    log_gamma = math.log(max(gamma, GAMMA_FLOOR))
    p0, p1, p2 = two_p[0], two_p[1], two_p[2]
    lo, hi = min(p0, p1, p2), max(p0, p1, p2)
    log_s = -log_gamma / hi if log_gamma >= 0.0 else -log_gamma / lo
    l0 = p0 * math.log(max(abs(ox / axes[0]), GAMMA_FLOOR))
    l1 = p1 * math.log(max(abs(oy / axes[1]), GAMMA_FLOOR))
    l2 = p2 * math.log(max(abs(oz / axes[2]), GAMMA_FLOOR))
    for _ in range(4):
        s0, s1, s2 = l0 + p0 * log_s, l1 + p1 * log_s, l2 + p2 * log_s
        peak = max(s0, s1, s2)
        e0, e1, e2 = math.exp(s0 - peak), math.exp(s1 - peak), math.exp(s2 - peak)
        total = e0 + e1 + e2
        slope = (p0 * e0 + p1 * e1 + p2 * e2) / total
        log_s -= (math.log(total) + peak) / slope
    return radius * (1.0 - math.exp(min(max(log_s, -POWER_LOG_CLIP), POWER_LOG_CLIP)))


@njit(cache=True, nogil=True)
def _flow(px, py, pz, goal, centres, velocities, axes, two_p, ellipsoid, params, c, scratch):
    """ū(P) of eq 2 for one UAV at ``(px, py, pz)``: ``centres``, ``velocities``, ``axes``
    and ``two_p`` (doubled exponents) ``(N, 3)``; ``params`` (ρ0, σ0, ϑ); ``c``: attraction,
    Υ; ``scratch``: ``(N, 6)`` work space."""
    attraction, upsilon = c[0], c[1]
    rho0, sigma0, theta = params[0], params[1], params[2]
    n_obs = centres.shape[0]
    tx, ty, tz = px - goal[0], py - goal[1], pz - goal[2]
    goal_distance = math.sqrt(tx * tx + ty * ty + tz * tz)
    scale = -attraction / max(goal_distance, _TINY)
    ux, uy, uz = tx * scale, ty * scale, tz * scale  # (1)
    # scratch columns: Γ, ∇Γ (3), surface distance, weight.
    for n in range(n_obs):
        ox, oy, oz = px - centres[n, 0], py - centres[n, 1], pz - centres[n, 2]
        sx, sy, sz = ox / axes[n, 0], oy / axes[n, 1], oz / axes[n, 2]
        if ellipsoid:
            g = sx * sx + sy * sy + sz * sz  # (A1)
            scratch[n, 1] = sx * (2.0 / axes[n, 0])  # (A4)
            scratch[n, 2] = sy * (2.0 / axes[n, 1])
            scratch[n, 3] = sz * (2.0 / axes[n, 2])
        else:
            g = 0.0
            for i, si in enumerate((sx, sy, sz)):
                m = abs(si)
                e2 = two_p[n, i]
                g += m**e2
                sign = 1.0 if si > 0.0 else (-1.0 if si < 0.0 else 0.0)
                scratch[n, 1 + i] = e2 / axes[n, i] * sign * m ** (e2 - 1.0)
        scratch[n, 0] = g
        radius = math.sqrt(ox * ox + oy * oy + oz * oz)
        scratch[n, 4] = _surface_distance(ox, oy, oz, axes[n], two_p[n], g, radius, ellipsoid)
    # (A3) weights from the gaps g_n = max(Γ_n − 1, floor).
    total = 0.0
    for n in range(n_obs):
        gap_n = max(scratch[n, 0] - 1.0, GAMMA_GAP_FLOOR)
        prod = 1.0
        for i in range(n_obs):
            gap_i = max(scratch[i, 0] - 1.0, GAMMA_GAP_FLOOR)
            prod *= gap_i / (gap_i + gap_n)
        scratch[n, 5] = prod
        total += prod
    vx = vy = vz = 0.0
    for n in range(n_obs):
        scratch[n, 5] /= total
        decay = scratch[n, 5] * math.exp(max(scratch[n, 0] * (-1.0 / upsilon), -80.0))
        vx += decay * velocities[n, 0]  # (A9)
        vy += decay * velocities[n, 1]
        vz += decay * velocities[n, 2]
    xx, xy, xz = ux - vx, uy - vy, uz - vz
    cos_t, sin_t = math.cos(theta), math.sin(theta)
    cx = cy = cz = 0.0
    guard = max(goal_distance, DISTANCE_FLOOR)
    for n in range(n_obs):
        gx, gy, gz = scratch[n, 1], scratch[n, 2], scratch[n, 3]
        t_sq = gx * gx + gy * gy + gz * gz
        w_t_dot_x = scratch[n, 5] * (gx * xx + gy * xy + gz * xz)
        log_gamma = math.log(min(max(scratch[n, 0], _LOG_LOW), _LOG_HIGH))
        product = guard * max(scratch[n, 4], DISTANCE_FLOOR)
        scaled_log = log_gamma * math.exp(min(1.0 / product - 1.0, -LOG_RHO_FLOOR))  # (A8)
        normal_power = math.exp(min(max(scaled_log / rho0, -POWER_LOG_CLIP), POWER_LOG_CLIP))
        tangent_power = math.exp(min(max(scaled_log / sigma0, -POWER_LOG_CLIP), POWER_LOG_CLIP))
        # (A5, A6) the unit tangent h_n.
        s = math.sqrt(gx * gx + gy * gy)
        t = max(math.sqrt(s * s + gz * gz), _TINY)
        if s <= _TINY * t:  # straight above or below the centre: ĥ1 = x̂
            h0, h1, h2 = cos_t, sin_t * gz / t, -sin_t * gy / t
        else:
            a = cos_t / max(s, _TINY)
            b = sin_t * gz / (max(s, _TINY) * t)
            h0, h1, h2 = a * gy + b * gx, b * gy - a * gx, -sin_t * s / t
        normal = w_t_dot_x / (normal_power * max(t_sq, _TINY * _TINY))  # (A7)
        tangent = w_t_dot_x / (tangent_power * max(math.sqrt(t_sq), _TINY))
        cx += normal * gx - tangent * h0
        cy += normal * gy - tangent * h1
        cz += normal * gz - tangent * h2
    return xx - cx + vx, xy - cy + vy, xz - cz + vz  # (2)


@njit(cache=True, nogil=True)
def _rotate(prev_c, prev_s, cmd_c, cmd_s, cos_max, sin_max):
    """:func:`~skyshield.envs.ifds._rotate_towards` for one pair of unit 2D vectors."""
    if prev_c * cmd_c + prev_s * cmd_s >= cos_max:
        return cmd_c, cmd_s
    side = math.copysign(sin_max, prev_c * cmd_s - prev_s * cmd_c + 0.0)
    return prev_c * cos_max - prev_s * side, prev_s * cos_max + prev_c * side


@njit(cache=True, nogil=True)
def _limit(vx, vy, vz, px, py, pz, k):
    """:func:`~skyshield.envs.ifds.limit_velocity` for one UAV with previous direction
    ``(px, py, pz)``; returns the applied speed and the new direction. ``k``: max speed,
    kinematic limits (0/1), cos and sin of the largest turn, sin of the lowest and highest
    climb, their angles."""
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    applied = min(speed, k[0])
    scale = 1.0 / max(speed, _TINY)
    ux, uy, uz = vx * scale, vy * scale, vz * scale
    if k[1] == 0.0:
        if speed > _TINY:
            return applied, ux, uy, uz
        return applied, px, py, pz
    cmd_h = math.sqrt(ux * ux + uy * uy)
    prev_h = math.sqrt(px * px + py * py)
    cmd_cx, cmd_sy = ux / max(cmd_h, _TINY), uy / max(cmd_h, _TINY)
    prev_cx, prev_sy = px / max(prev_h, _TINY), py / max(prev_h, _TINY)
    cmd_bad, prev_bad = cmd_h <= _TINY, prev_h <= _TINY
    if cmd_bad:
        cmd_cx, cmd_sy = (1.0, 0.0) if prev_bad else (prev_cx, prev_sy)
    if prev_bad:
        prev_cx, prev_sy = cmd_cx, cmd_sy
    if speed <= _TINY:
        cmd_h, uz = prev_h, pz
    head_c, head_s = _rotate(prev_cx, prev_sy, cmd_cx, cmd_sy, k[2], k[3])
    climb_c, climb_s = _rotate(prev_h, pz, cmd_h, uz, k[2], k[3])
    if climb_s < k[4]:
        climb_c, climb_s = math.cos(k[6]), math.sin(k[6])
    elif climb_s > k[5]:
        climb_c, climb_s = math.cos(k[7]), math.sin(k[7])
    return applied, climb_c * head_c, climb_c * head_s, climb_s


@njit(cache=True, nogil=True)
def _rollout(
    position,
    direction,
    row,
    params,
    has_after,
    after,
    commit,
    goal,
    centres,
    velocities,
    axes,
    two_p,
    ellipsoid,
    radii,
    spread,
    trusted,
    growth,
    closing,
    has_drift,
    drift,
    has_picture,
    picture_centres,
    picture_velocities,
    sensed_range,
    flow_c,
    limit_k,
    dt,
):
    columns = position.shape[0]
    horizon = centres.shape[0] - 1
    n_obs = centres.shape[2]
    lowest = np.full(columns, np.inf)
    reach = np.empty(columns)
    has_spread = spread.shape[0] > 1
    scratch = np.empty((n_obs, 6))
    seen_c = np.empty((n_obs, 3))
    seen_v = np.empty((n_obs, 3))
    for col in range(columns):
        r = row[col]
        px, py, pz = position[col, 0], position[col, 1], position[col, 2]
        dx, dy, dz = direction[col, 0], direction[col, 1], direction[col, 2]
        flying = params[col]
        best = np.inf
        for step in range(1, horizon + 1):
            if has_after and step == commit + 1:
                flying = after
            if has_picture:
                # The flow reads the onboard picture (the first step: the present one, as
                # it is); later, within the onboard sensor's range, the cross-check has
                # placed each track on the intruder itself.
                for n in range(n_obs):
                    ox = px - centres[step - 1, r, n, 0]
                    oy = py - centres[step - 1, r, n, 1]
                    oz = pz - centres[step - 1, r, n, 2]
                    near = step > 1 and ox * ox + oy * oy + oz * oz <= sensed_range**2
                    source_c = centres if near else picture_centres
                    source_v = velocities if near else picture_velocities
                    for i in range(3):
                        seen_c[n, i] = source_c[step - 1, r, n, i]
                        seen_v[n, i] = source_v[step - 1, r, n, i]
                flow_centres, flow_velocities = seen_c, seen_v
            else:
                flow_centres, flow_velocities = centres[step - 1, r], velocities[step - 1, r]
            vx, vy, vz = _flow(
                px,
                py,
                pz,
                goal,
                flow_centres,
                flow_velocities,
                axes,
                two_p,
                ellipsoid,
                flying,
                flow_c,
                scratch,
            )
            speed, dx, dy, dz = _limit(vx, vy, vz, dx, dy, dz, limit_k)
            ux, uy, uz = dx * speed, dy * speed, dz * speed
            if has_drift:
                ux += drift[step - 1, r, 0]
                uy += drift[step - 1, r, 1]
                uz += drift[step - 1, r, 2]
            px += ux * dt
            py += uy * dt
            pz += uz * dt
            for n in range(n_obs):
                if step > trusted[r, n]:
                    continue
                ox = px - centres[step, r, n, 0]
                oy = py - centres[step, r, n, 1]
                oz = pz - centres[step, r, n, 2]
                distance = math.sqrt(ox * ox + oy * oy + oz * oz)
                gap = distance - radii[n] - growth * step * dt
                if closing > 0.0:  # the approach speed times the closing allowance
                    rx = ux - velocities[step, r, n, 0]
                    ry = uy - velocities[step, r, n, 1]
                    rz = uz - velocities[step, r, n, 2]
                    approach = -(ox * rx + oy * ry + oz * rz) / max(distance, _TINY)
                    gap -= closing * max(approach, 0.0)
                if has_spread:
                    gap -= spread[step, r, n]
                best = min(best, gap)
        lowest[col] = best
        gx, gy, gz = px - goal[0], py - goal[1], pz - goal[2]
        reach[col] = math.sqrt(gx * gx + gy * gy + gz * gz)
    return lowest, reach


def clearance_rollout(
    position: np.ndarray,
    direction: np.ndarray,
    row: np.ndarray,
    params: np.ndarray,
    goal: np.ndarray,
    centres: np.ndarray,
    velocities: np.ndarray,
    axes: np.ndarray,
    exponents: np.ndarray,
    radii: np.ndarray,
    constants: IFDSConstants,
    *,
    after: np.ndarray | None = None,
    commit: int = 1,
    spread: np.ndarray | None = None,
    trusted: np.ndarray | None = None,
    growth: float = 0.0,
    closing: float = 0.0,
    drift: np.ndarray | None = None,
    picture: tuple[np.ndarray, np.ndarray] | None = None,
    sensed_range: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Smallest predicted gap of each of ``K`` columns over the forecast's horizon, and
    where each column ends.

    Args:
        position, direction: ``(K, 3)`` believed position and unit direction of flight.
        row: ``(K,)`` the forecast row (the UAV) of each column.
        params: ``(K, 3)`` the IFDS parameters (ρ0, σ0, ϑ) each column flies.
        goal: ``(3,)``.
        centres, velocities: ``(H + 1, R, N, 3)`` intruder positions and velocities per
            look-ahead step and forecast row.
        axes, exponents: ``(3, N, 1)`` obstacle shapes; radii: ``(N,)`` protection radii.
        constants: the flow's and the UAV's constants.
        after, commit: ``(3,)`` parameters flown from step ``commit + 1`` on (the backup).
        spread: ``(H + 1, R, N)`` metres subtracted from each gap (the forecast's bound).
        trusted: ``(R, N)`` look-ahead steps each intruder is predicted for (default all).
        growth: metres per second of look-ahead subtracted from each gap.
        closing: seconds of the approach speed (the rate at which the UAV and the intruder
            close, where they do) subtracted from each gap.
        drift: ``(H, R, 3)`` a velocity added to the UAV's own motion at each look-ahead
            step (an estimated wind: it moves the UAV, not its direction of flight).
        picture: ``(H + 1, R, N, 3)`` centres and velocities of the onboard picture the
            flow will read at each look-ahead step (stale, extrapolated reports), where it
            differs from the intruders' predicted motion ``centres``/``velocities`` (on
            which the gaps are scored); None: the flow reads ``centres``.
        sensed_range: with ``picture``, the range (m) within which the flow reads
            ``centres`` instead (the onboard sensor's cross-check puts a track there on the
            intruder itself); 0: nowhere.

    Returns:
        ``(K,)`` the smallest ``|P − O_n| − R_n − spread − growth · t`` (+inf if no intruder
        is trusted at any step), and ``(K,)`` the distance to the goal after the horizon.
    """
    horizon = centres.shape[0] - 1
    n_obs = centres.shape[2]
    f64 = np.float64
    low = math.radians(constants.min_climb_deg)
    high = math.radians(min(constants.max_climb_deg, 90.0))
    step = math.radians(constants.max_turn_deg)
    limit_k = np.array(
        [
            constants.max_speed,
            1.0 if constants.kinematic_limits else 0.0,
            math.cos(step),
            math.sin(step),
            math.sin(low),
            math.sin(high),
            low,
            high,
        ]
    )
    if trusted is None:
        trusted = np.full((centres.shape[1], n_obs), horizon, dtype=np.int64)
    return _rollout(
        np.ascontiguousarray(position, f64),
        np.ascontiguousarray(direction, f64),
        np.ascontiguousarray(row, np.int64),
        np.ascontiguousarray(params, f64),
        after is not None,
        np.zeros(3) if after is None else np.asarray(after, f64).reshape(3),
        int(commit),
        np.ascontiguousarray(goal, f64).reshape(3),
        np.ascontiguousarray(centres, f64),
        np.ascontiguousarray(velocities, f64),
        np.ascontiguousarray(axes[..., 0].T, f64),
        np.ascontiguousarray(2.0 * exponents[..., 0].T, f64),
        bool(np.all(exponents == 1.0)),
        np.ascontiguousarray(radii, f64).reshape(n_obs),
        np.zeros((1, 1, 1)) if spread is None else np.ascontiguousarray(spread, f64),
        np.ascontiguousarray(trusted, np.int64),
        float(growth),
        float(closing),
        drift is not None,
        np.zeros((1, 1, 3)) if drift is None else np.ascontiguousarray(drift, f64),
        picture is not None,
        np.zeros((1, 1, 1, 3)) if picture is None else np.ascontiguousarray(picture[0], f64),
        np.zeros((1, 1, 1, 3)) if picture is None else np.ascontiguousarray(picture[1], f64),
        float(sensed_range),
        np.array([constants.attraction, constants.upsilon]),
        limit_k,
        float(constants.dt),
    )
