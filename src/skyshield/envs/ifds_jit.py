"""The simulator's step and the run-time monitor's rollout, compiled (Numba).

The NumPy kernels of :mod:`skyshield.envs.ifds` and :mod:`skyshield.envs.paths` stay the
readable reference and the test oracle; these are their compiled twins, eq by eq with the
same numerical guards (module docstring of :mod:`skyshield.envs.ifds`):

* **the simulator's step** (:class:`~skyshield.envs.simulator.DeconflictionSim`):
  :func:`flow_velocity` (eqs 1–2, A1–A9, then the kinematic limits), :func:`obstacle_geometry`
  (A1, A4, the surface distance), :func:`advance_paths`, :func:`observation` (eq 4) and
  :func:`reward_and_conflicts` (eqs 5–8 and the conflict metrics). Each is a few loops over the
  batch with no call inside where it can be, so that LLVM vectorises them; a step is a few
  compiled calls instead of dozens of small NumPy operations. The geometry (on ellipsoids), the
  paths, the observation and the reward are the reference's arithmetic bit for bit (tested).
  The simulator takes them unless :func:`disabled` is in force;
* **the monitor's rollout**: :func:`clearance_rollout` flies ``K`` independent columns (a UAV
  and one candidate action) ``H`` steps through the flow and the kinematic limits, against
  intruders whose motion is given per look-ahead step, and returns each column's smallest gap
  to a protection sphere. All columns advance together, a look-ahead step at a time, through
  the step's own geometry and flow kernels, so that a horizon of 80 steps is one call.

The flow's transcendentals are float64 here (the reference evaluates them in float32, which
NumPy vectorises), so flow and rollout agree with the reference to about 1e-7 relative per
step, far below any physical effect; the rollout is the compiled step's arithmetic exactly.
Numba evaluates them one at a time (no vector math library here): ``exp`` and ``log`` are
about half of the compiled flow's time. Everything is serial (one thread): the evaluation
already runs one process per core.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator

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
    ObstacleGeometry,
)

_LOG_LOW, _LOG_HIGH = _F32_LOG_RANGE

_ENABLED: contextvars.ContextVar[bool] = contextvars.ContextVar("ifds_jit", default=True)


def enabled() -> bool:
    """Whether the simulator steps with these kernels (False inside :func:`disabled`)."""
    return _ENABLED.get()


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within the block, the simulator takes the NumPy kernel of :mod:`skyshield.envs.ifds`
    (the reference: the tests compare the two)."""
    token = _ENABLED.set(False)
    try:
        yield
    finally:
        _ENABLED.reset(token)


@njit(cache=True, nogil=True, error_model="numpy")
def _surface_distance(ox, oy, oz, axes, two_p, n, gamma, radius, ellipsoid):
    """:func:`~skyshield.envs.ifds.radial_surface_distance` for obstacle ``n`` (``axes``,
    ``two_p``: ``(N, 3)`` semi-axes and doubled exponents; whole arrays and an index rather
    than row views, which would cost a reference count each in the inner loop)."""
    if ellipsoid:
        return radius - radius / math.sqrt(max(gamma, GAMMA_FLOOR))
    log_gamma = math.log(max(gamma, GAMMA_FLOOR))
    p0, p1, p2 = two_p[n, 0], two_p[n, 1], two_p[n, 2]
    lo, hi = min(p0, p1, p2), max(p0, p1, p2)
    log_s = -log_gamma / hi if log_gamma >= 0.0 else -log_gamma / lo
    l0 = p0 * math.log(max(abs(ox / axes[n, 0]), GAMMA_FLOOR))
    l1 = p1 * math.log(max(abs(oy / axes[n, 1]), GAMMA_FLOOR))
    l2 = p2 * math.log(max(abs(oz / axes[n, 2]), GAMMA_FLOOR))
    for _ in range(4):
        s0, s1, s2 = l0 + p0 * log_s, l1 + p1 * log_s, l2 + p2 * log_s
        peak = max(s0, s1, s2)
        e0, e1, e2 = math.exp(s0 - peak), math.exp(s1 - peak), math.exp(s2 - peak)
        total = e0 + e1 + e2
        slope = (p0 * e0 + p1 * e1 + p2 * e2) / total
        log_s -= (math.log(total) + peak) / slope
    return radius * (1.0 - math.exp(min(max(log_s, -POWER_LOG_CLIP), POWER_LOG_CLIP)))


@njit(cache=True, nogil=True, error_model="numpy")
def _rotate(prev_c, prev_s, cmd_c, cmd_s, cos_max, sin_max):
    """:func:`~skyshield.envs.ifds._rotate_towards` for one pair of unit 2D vectors."""
    if prev_c * cmd_c + prev_s * cmd_s >= cos_max:
        return cmd_c, cmd_s
    side = math.copysign(sin_max, prev_c * cmd_s - prev_s * cmd_c + 0.0)
    return prev_c * cos_max - prev_s * side, prev_s * cos_max + prev_c * side


@njit(cache=True, nogil=True, error_model="numpy")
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


def _flow_constants(constants: IFDSConstants) -> np.ndarray:
    """``c`` of :func:`_flow_and_limit`: attraction C and Υ."""
    return np.array([constants.attraction, constants.upsilon])


def _limit_constants(constants: IFDSConstants) -> np.ndarray:
    """``k`` of :func:`_limit`."""
    low = math.radians(constants.min_climb_deg)
    high = math.radians(min(constants.max_climb_deg, 90.0))
    step = math.radians(constants.max_turn_deg)
    return np.array(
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


Shapes = tuple[np.ndarray, np.ndarray, bool]


def shapes(axes: np.ndarray, exponents: np.ndarray) -> Shapes:
    """``(3, N, 1)`` semi-axes and exponents as the kernels read them: ``(N, 3)`` axes,
    ``(N, 3)`` doubled exponents, and whether every obstacle is an ellipsoid."""
    return (
        np.ascontiguousarray(axes[..., 0].T, np.float64),
        np.ascontiguousarray(2.0 * exponents[..., 0].T, np.float64),
        bool(np.all(exponents == 1.0)),
    )


# ------------------------------------------------------------------ the simulator's step
@njit(cache=True, nogil=True)
def _flow_workspace(n_obs, columns):
    """Scratch arrays of :func:`_flow_and_limit` for ``columns`` UAVs and ``n_obs``
    obstacles (a caller that steps many times keeps one)."""
    per_vector = np.empty((5, 3, columns))  # x, v_obs, correction, velocity, direction
    per_obstacle = np.empty((6, n_obs, columns))
    per_column = np.empty((4, columns))  # guard, total, cos ϑ, sin ϑ
    return per_vector, per_obstacle, per_column


@njit(cache=True, nogil=True, error_model="numpy")
def _flow_and_limit(
    believed, goal, velocities, gamma, grad, surface, rho0, sigma0, theta, direction, c, k, ws
):
    """Eqs 1–2 and the kinematic limits for a batch, from the geometry at ``believed``
    (:func:`_geometry`). Structure of arrays: each loop runs over the batch ``b`` with no
    call inside where it can, so that LLVM vectorises it; the transcendentals, which Numba
    evaluates one by one, have loops of their own. ``believed``, ``direction`` ``(3, B)``;
    ``velocities``, ``grad`` ``(3, N, B)``; ``gamma``, ``surface`` ``(N, B)``; ``rho0``,
    ``sigma0``, ``theta`` ``(B,)``; ``ws``: :func:`_flow_workspace`. Returns the applied
    velocity and the new direction, views into ``ws``; ``direction`` may be that view itself
    (the rollout passes it back), since each column reads it before writing it."""
    attraction, upsilon = c[0], c[1]
    n_obs, columns = gamma.shape[0], gamma.shape[1]
    per_vector, per_obstacle, per_column = ws
    x, v_obs, correction = per_vector[0], per_vector[1], per_vector[2]  # x: u − v_obs
    velocity, heading = per_vector[3], per_vector[4]
    weight, work, scaled_log = per_obstacle[0], per_obstacle[1], per_obstacle[2]
    gain, normal_power, tangent_power = per_obstacle[3], per_obstacle[4], per_obstacle[5]
    guard, total, cos_t, sin_t = per_column[0], per_column[1], per_column[2], per_column[3]
    v_obs[:] = 0.0
    correction[:] = 0.0
    total[:] = 0.0
    for b in range(columns):  # (1)
        tx, ty, tz = believed[0, b] - goal[0], believed[1, b] - goal[1], believed[2, b] - goal[2]
        distance = math.sqrt(tx * tx + ty * ty + tz * tz)
        scale = -attraction / max(distance, _TINY)
        x[0, b], x[1, b], x[2, b] = tx * scale, ty * scale, tz * scale
        guard[b] = max(distance, DISTANCE_FLOOR)
    for n in range(n_obs):  # (A3) w_n ∝ Π_i g_i / (g_i + g_n)
        for b in range(columns):
            gap_n = max(gamma[n, b] - 1.0, GAMMA_GAP_FLOOR)
            prod = 1.0
            for i in range(n_obs):
                gap_i = max(gamma[i, b] - 1.0, GAMMA_GAP_FLOOR)
                prod *= gap_i / (gap_i + gap_n)
            weight[n, b] = prod
            total[b] += prod
    for n in range(n_obs):
        for b in range(columns):
            weight[n, b] /= total[b]
            work[n, b] = max(gamma[n, b] * (-1.0 / upsilon), -80.0)
    for n in range(n_obs):
        for b in range(columns):
            work[n, b] = math.exp(work[n, b])
    for n in range(n_obs):  # (A9)
        for b in range(columns):
            decay = weight[n, b] * work[n, b]
            for i in range(3):
                v_obs[i, b] += decay * velocities[i, n, b]
    for i in range(3):
        for b in range(columns):
            x[i, b] -= v_obs[i, b]
    # (A8) Γ^{1/ρ_n} and Γ^{1/σ_n}: log Γ · exp(1/(d(P,P_d) d(P,O_n)) − 1) / ρ0 (σ0).
    for n in range(n_obs):
        for b in range(columns):
            scaled_log[n, b] = math.log(min(max(gamma[n, b], _LOG_LOW), _LOG_HIGH))
            product = guard[b] * max(surface[n, b], DISTANCE_FLOOR)
            gain[n, b] = min(1.0 / product - 1.0, -LOG_RHO_FLOOR)
    for n in range(n_obs):
        for b in range(columns):
            scaled_log[n, b] *= math.exp(gain[n, b])
    for n in range(n_obs):
        for b in range(columns):
            clip = POWER_LOG_CLIP
            normal_power[n, b] = min(max(scaled_log[n, b] / rho0[b], -clip), clip)
            tangent_power[n, b] = min(max(scaled_log[n, b] / sigma0[b], -clip), clip)
    for n in range(n_obs):
        for b in range(columns):
            normal_power[n, b] = math.exp(normal_power[n, b])
            tangent_power[n, b] = math.exp(tangent_power[n, b])
    for b in range(columns):
        cos_t[b], sin_t[b] = math.cos(theta[b]), math.sin(theta[b])
    for n in range(n_obs):  # (A5–A7)
        for b in range(columns):
            gx, gy, gz = grad[0, n, b], grad[1, n, b], grad[2, n, b]
            t_sq = gx * gx + gy * gy + gz * gz
            w_t_dot_x = weight[n, b] * (gx * x[0, b] + gy * x[1, b] + gz * x[2, b])
            s = math.sqrt(gx * gx + gy * gy)
            t = max(math.sqrt(s * s + gz * gz), _TINY)
            if s <= _TINY * t:  # straight above or below the centre: ĥ1 = x̂
                h0, h1, h2 = cos_t[b], sin_t[b] * gz / t, -sin_t[b] * gy / t
            else:
                a = cos_t[b] / max(s, _TINY)
                e = sin_t[b] * gz / (max(s, _TINY) * t)
                h0, h1, h2 = a * gy + e * gx, e * gy - a * gx, -sin_t[b] * s / t
            normal = w_t_dot_x / (normal_power[n, b] * max(t_sq, _TINY * _TINY))
            tangent = w_t_dot_x / (tangent_power[n, b] * max(math.sqrt(t_sq), _TINY))
            correction[0, b] += normal * gx - tangent * h0
            correction[1, b] += normal * gy - tangent * h1
            correction[2, b] += normal * gz - tangent * h2
    for b in range(columns):  # (2), then the limits
        vx = x[0, b] - correction[0, b] + v_obs[0, b]
        vy = x[1, b] - correction[1, b] + v_obs[1, b]
        vz = x[2, b] - correction[2, b] + v_obs[2, b]
        speed, dx, dy, dz = _limit(vx, vy, vz, direction[0, b], direction[1, b], direction[2, b], k)
        velocity[0, b], velocity[1, b], velocity[2, b] = dx * speed, dy * speed, dz * speed
        heading[0, b], heading[1, b], heading[2, b] = dx, dy, dz
    return velocity, heading


def flow_velocity(
    believed: np.ndarray,
    goal: np.ndarray,
    centres: np.ndarray,
    velocities: np.ndarray,
    axes: np.ndarray,
    exponents: np.ndarray,
    params: np.ndarray,
    direction: np.ndarray,
    constants: IFDSConstants,
    geometry: ObstacleGeometry | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~skyshield.envs.ifds.ifds_velocity` followed by
    :func:`~skyshield.envs.ifds.limit_velocity`, compiled, for a batch.

    Args:
        believed: ``(3, B)`` positions at which the flow is evaluated.
        goal: ``(3, 1)`` or ``(3,)`` the goal.
        centres, velocities: ``(3, N, B)`` obstacle centres and velocities (as reported).
        axes, exponents: ``(3, N, 1)`` obstacle shapes.
        params: ``(B, 3)`` the IFDS parameters (ρ0, σ0, ϑ).
        direction: ``(3, B)`` unit directions of flight of the previous step.
        constants: the flow's and the UAV's constants.
        geometry: :func:`obstacle_geometry` at ``believed``, if the caller has it.

    Returns:
        The applied velocity ``(3, B)`` and the new unit direction of flight ``(3, B)``.
    """
    f64 = np.float64
    if geometry is None:
        geometry = obstacle_geometry(believed, centres, axes, exponents)
    gamma, grad, surface, _ = geometry
    rho0, sigma0, theta = np.ascontiguousarray(np.asarray(params, f64).T)
    contiguous = np.ascontiguousarray  # one compiled signature
    return _flow_and_limit(
        contiguous(believed, f64),
        contiguous(goal, f64).reshape(3),
        contiguous(velocities, f64),
        contiguous(gamma),
        contiguous(grad),
        contiguous(surface),
        rho0,
        sigma0,
        theta,
        contiguous(direction, f64),
        _flow_constants(constants),
        _limit_constants(constants),
        _flow_workspace(gamma.shape[0], gamma.shape[1]),
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _geometry(position, centres, axes, two_p, ellipsoid):
    """:func:`_geometry_into` new arrays."""
    n_obs, columns = centres.shape[1], centres.shape[2]
    gamma = np.empty((n_obs, columns))
    grad = np.empty((3, n_obs, columns))
    surface = np.empty((n_obs, columns))
    radius = np.empty((n_obs, columns))
    _geometry_into(position, centres, axes, two_p, ellipsoid, gamma, grad, surface, radius)
    return gamma, grad, surface, radius


@njit(cache=True, nogil=True, error_model="numpy")
def _geometry_into(position, centres, axes, two_p, ellipsoid, gamma, grad, surface, radius):
    """Γ (A1), ∇Γ (A4), the radial surface distance and ``|P − O_n|`` for a batch:
    ``position`` ``(3, B)``, ``centres`` ``(3, N, B)``, written into the last four arrays.
    The ellipsoid loop has no call inside, so it vectorises; it is bit for bit the NumPy
    kernel's arithmetic."""
    n_obs, columns = centres.shape[1], centres.shape[2]
    for n in range(n_obs):
        a0, a1, a2 = axes[n, 0], axes[n, 1], axes[n, 2]
        if ellipsoid:
            for b in range(columns):
                ox = position[0, b] - centres[0, n, b]
                oy = position[1, b] - centres[1, n, b]
                oz = position[2, b] - centres[2, n, b]
                sx, sy, sz = ox / a0, oy / a1, oz / a2
                g = sx * sx + sy * sy + sz * sz
                grad[0, n, b] = sx * (2.0 / a0)
                grad[1, n, b] = sy * (2.0 / a1)
                grad[2, n, b] = sz * (2.0 / a2)
                gamma[n, b] = g
                r = math.sqrt(ox * ox + oy * oy + oz * oz)
                radius[n, b] = r
                surface[n, b] = r - r / math.sqrt(max(g, GAMMA_FLOOR))
            continue
        for b in range(columns):
            ox = position[0, b] - centres[0, n, b]
            oy = position[1, b] - centres[1, n, b]
            oz = position[2, b] - centres[2, n, b]
            g = 0.0
            for i, oi in enumerate((ox, oy, oz)):
                si = oi / axes[n, i]
                m = abs(si)
                e2 = two_p[n, i]
                g += m**e2
                sign = 1.0 if si > 0.0 else (-1.0 if si < 0.0 else 0.0)
                grad[i, n, b] = e2 / axes[n, i] * sign * m ** (e2 - 1.0)
            gamma[n, b] = g
            r = math.sqrt(ox * ox + oy * oy + oz * oz)
            radius[n, b] = r
            surface[n, b] = _surface_distance(ox, oy, oz, axes, two_p, n, g, r, False)


def obstacle_geometry(
    position: np.ndarray,
    centres: np.ndarray,
    axes: np.ndarray,
    exponents: np.ndarray,
    kernel_shapes: Shapes | None = None,
) -> ObstacleGeometry:
    """:func:`~skyshield.envs.ifds.obstacle_geometry`, compiled (same arguments, same
    result); ``kernel_shapes``: :func:`shapes` of ``axes`` and ``exponents``, if the caller
    keeps them."""
    f64 = np.float64
    if kernel_shapes is None:
        kernel_shapes = shapes(axes, exponents)
    return ObstacleGeometry(
        *_geometry(
            np.ascontiguousarray(position, f64), np.ascontiguousarray(centres, f64), *kernel_shapes
        )
    )


@njit(cache=True, nogil=True, error_model="numpy")
def advance_paths(params, clock, previous, cos, sin, rot_cos, rot_sin, amp_freq, centres, rates):
    """:meth:`~skyshield.envs.paths.PathState.advance` in place, bit for bit: rotate each
    obstacle's phase by ``±ω ΔT`` and assemble its centre and velocity. Returns the ``(N, B)``
    mask of the obstacles whose reversal time falls inside this step (the caller puts their
    phase in closed form and assembles them again)."""
    n_obs, columns = params.shape[1], params.shape[2]
    crossing = np.empty((n_obs, columns), dtype=np.bool_)
    slope = np.empty((n_obs, columns))
    tau = np.empty((n_obs, columns))
    for n in range(n_obs):
        for b in range(columns):
            reverse_at, now = params[15, n, b], clock[b]
            forward = now <= reverse_at
            crossing[n, b] = previous[b] <= reverse_at and not forward
            slope[n, b] = 1.0 if forward else -1.0
            tau[n, b] = now if forward else 2.0 * reverse_at - now
    for i in range(3):
        for n in range(n_obs):
            for b in range(columns):
                turn = rot_sin[i, n, b] * slope[n, b]
                c, s = cos[i, n, b], sin[i, n, b]
                c_new = c * rot_cos[i, n, b] - s * turn
                s_new = s * rot_cos[i, n, b] + c * turn
                cos[i, n, b], sin[i, n, b] = c_new, s_new
                centre = params[i, n, b] + params[3 + i, n, b] * tau[n, b]
                centres[i, n, b] = centre + params[6 + i, n, b] * c_new
                rates[i, n, b] = slope[n, b] * (params[3 + i, n, b] - amp_freq[i, n, b] * s_new)
    return crossing


@njit(cache=True, nogil=True, error_model="numpy")
def observation(goal, believed, centres, velocities, surface, bound):
    """:meth:`~skyshield.envs.simulator.DeconflictionSim.observe` bit for bit: eq 4 for the
    obstacle nearest by surface distance (the first of equals), clipped, as ``(B, 9)``
    float32."""
    n_obs, columns = surface.shape[0], surface.shape[1]
    obs = np.empty((columns, 9), dtype=np.float32)
    for b in range(columns):
        nearest = 0
        for n in range(1, n_obs):
            if surface[n, b] < surface[nearest, b]:
                nearest = n
        for i in range(3):
            here = believed[i, b]
            obs[b, i] = min(max(goal[i] - here, -bound), bound)
            obs[b, 3 + i] = min(max(centres[i, nearest, b] - here, -bound), bound)
            obs[b, 6 + i] = min(max(velocities[i, nearest, b], -bound), bound)
    return obs


@njit(cache=True, nogil=True, error_model="numpy")
def reward_and_conflicts(
    centre_distance,
    radii,
    position,
    goal,
    goal_scale,
    goal_tolerance,
    weights,
    inside,
    conflicts,
    steps_in_conflict,
    min_separation,
    reached_goal,
):
    """The reward of eqs 5–8 and the conflict metrics, bit for bit
    :meth:`~skyshield.envs.simulator.DeconflictionSim._reward_and_conflicts`: ``weights``
    are λ1, λ2, λ3, r, C2, C1; the metrics and ``inside`` ``(N, B)`` are updated in place."""
    n_obs, columns = centre_distance.shape[0], centre_distance.shape[1]
    collision_w, distance_w, threat_w, margin, offset, bonus = weights
    reward = np.empty(columns)
    for b in range(columns):
        nearest, entered, any_inside = 0, 0, False
        gap = centre_distance[0, b] - radii[0]
        for n in range(n_obs):
            clearance = centre_distance[n, b] - radii[n]
            if clearance < gap:
                nearest, gap = n, clearance
            now = clearance <= 0.0
            entered += now and not inside[n, b]
            any_inside |= now
            inside[n, b] = now
        radius = radii[nearest]
        tx, ty, tz = position[0, b] - goal[0], position[1, b] - goal[1], position[2, b] - goal[2]
        goal_distance = math.sqrt(tx * tx + ty * ty + tz * tz)
        reached = goal_distance <= goal_tolerance
        if gap <= 0.0:
            reward[b] = collision_w * (gap / radius - 1.0)
        else:
            r_distance = bonus * reached - goal_distance / goal_scale
            r_threat = 0.0
            if gap < margin:
                r_threat = (gap - margin) / (radius + margin) - offset
            reward[b] = distance_w * r_distance + threat_w * r_threat
        conflicts[b] += entered
        steps_in_conflict[b] += any_inside
        min_separation[b] = min(min_separation[b], gap)
        reached_goal[b] |= reached
    return reward


# ------------------------------------------------------------------ the monitor's rollout
@njit(cache=True, nogil=True, error_model="numpy")
def _reach_gap(x, y, z, reach_centres, reach_radius, step, r, n):  # pragma: no cover - compiled
    """The gap from ``(x, y, z)`` to intruder ``n``'s reachable set at ``step`` (row ``r``):
    the set lies within two balls (the positions it can reach at its envelope's acceleration,
    and at its speed limit), so the gap to their intersection is at least the larger of the
    gaps to each (before the protection radius)."""
    bound = -np.inf
    for ball in range(2):
        ox = x - reach_centres[ball, step, r, n, 0]
        oy = y - reach_centres[ball, step, r, n, 1]
        oz = z - reach_centres[ball, step, r, n, 2]
        distance = math.sqrt(ox * ox + oy * oy + oz * oz)
        bound = max(bound, distance - reach_radius[ball, step, r, n])
    return bound


@njit(cache=True, nogil=True, error_model="numpy")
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
    stop_below,
    reach_centres,
    reach_radius,
):
    total = position.shape[0]
    horizon = centres.shape[0] - 1
    n_obs = centres.shape[2]
    reach_steps = reach_centres.shape[1] - 1
    lowest_all = np.full(total, np.inf)
    reach_all = np.full(total, np.nan)
    assured_all = np.full(total, np.inf)
    has_spread = spread.shape[0] > 1
    # All columns advance together, one look-ahead step at a time, through the simulator's
    # batched kernels (structure of arrays: (3, K) positions, (3, N, K) intruders). A
    # column whose gap has fallen below its stop_below is done: every few steps the columns
    # still running are packed together (each column's arithmetic is its own, so the others'
    # results are bit for bit what they would have been).
    ids = np.arange(total)
    row = row.copy()
    lowest = np.full(total, np.inf)
    assured = np.full(total, np.inf)
    here = np.ascontiguousarray(position.T)
    heading = np.ascontiguousarray(direction.T)
    rho0, sigma0, theta = params[:, 0].copy(), params[:, 1].copy(), params[:, 2].copy()
    columns = total
    seen_c = np.empty((3, n_obs, columns))
    seen_v = np.empty((3, n_obs, columns))
    gamma, surface, radius = np.empty((3, n_obs, columns))
    grad = np.empty((3, n_obs, columns))
    ws = _flow_workspace(n_obs, columns)
    for step in range(1, horizon + 1):
        if has_after and step == commit + 1:
            rho0[:], sigma0[:], theta[:] = after[0], after[1], after[2]
        if step % _PACK_EVERY == 0:
            running = 0
            for col in range(columns):
                if min(lowest[col], assured[col]) < stop_below[ids[col]]:
                    lowest_all[ids[col]] = lowest[col]
                    assured_all[ids[col]] = assured[col]
                else:
                    running += 1
            if running == 0:
                return lowest_all, reach_all, assured_all
            if running < columns:
                keep = np.empty(running, np.int64)
                j = 0
                for col in range(columns):
                    if not min(lowest[col], assured[col]) < stop_below[ids[col]]:
                        keep[j] = col
                        j += 1
                ids, row, lowest = ids[keep], row[keep], lowest[keep]
                assured = assured[keep]
                here = np.ascontiguousarray(here[:, keep])
                heading = np.ascontiguousarray(heading[:, keep])
                rho0, sigma0, theta = rho0[keep], sigma0[keep], theta[keep]
                columns = running
                seen_c = np.empty((3, n_obs, columns))
                seen_v = np.empty((3, n_obs, columns))
                gamma, surface, radius = np.empty((3, n_obs, columns))
                grad = np.empty((3, n_obs, columns))
                ws = _flow_workspace(n_obs, columns)
        for col in range(columns):
            r = row[col]
            for n in range(n_obs):
                source_c, source_v = centres, velocities
                if has_picture:
                    # The flow reads the onboard picture (the first step: the present one, as
                    # it is); later, within the onboard sensor's range, the cross-check has
                    # placed each track on the intruder itself.
                    ox = here[0, col] - centres[step - 1, r, n, 0]
                    oy = here[1, col] - centres[step - 1, r, n, 1]
                    oz = here[2, col] - centres[step - 1, r, n, 2]
                    near = step > 1 and ox * ox + oy * oy + oz * oz <= sensed_range**2
                    if not near:
                        source_c, source_v = picture_centres, picture_velocities
                for i in range(3):
                    seen_c[i, n, col] = source_c[step - 1, r, n, i]
                    seen_v[i, n, col] = source_v[step - 1, r, n, i]
        _geometry_into(here, seen_c, axes, two_p, ellipsoid, gamma, grad, surface, radius)
        velocity, heading = _flow_and_limit(
            here,
            goal,
            seen_v,
            gamma,
            grad,
            surface,
            rho0,
            sigma0,
            theta,
            heading,
            flow_c,
            limit_k,
            ws,
        )
        for col in range(columns):
            r = row[col]
            ux, uy, uz = velocity[0, col], velocity[1, col], velocity[2, col]
            if has_drift:
                ux += drift[step - 1, r, 0]
                uy += drift[step - 1, r, 1]
                uz += drift[step - 1, r, 2]
            px = here[0, col] + ux * dt
            py = here[1, col] + uy * dt
            pz = here[2, col] + uz * dt
            here[0, col], here[1, col], here[2, col] = px, py, pz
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
                lowest[col] = min(lowest[col], gap)
            if step <= reach_steps:
                for n in range(n_obs):
                    bound = _reach_gap(px, py, pz, reach_centres, reach_radius, step, r, n)
                    assured[col] = min(assured[col], bound - radii[n])
    for col in range(columns):
        gx, gy, gz = here[0, col] - goal[0], here[1, col] - goal[1], here[2, col] - goal[2]
        reach_all[ids[col]] = math.sqrt(gx * gx + gy * gy + gz * gz)
        lowest_all[ids[col]] = lowest[col]
        assured_all[ids[col]] = assured[col]
    return lowest_all, reach_all, assured_all


#: How often (look-ahead steps) the monitor's rollout packs the columns still running.
_PACK_EVERY = 8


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
    stop_below: np.ndarray | None = None,
    reach: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smallest predicted gap of each of ``K`` columns over the forecast's horizon, where
    each column ends, and its smallest gap to the intruders' reachable sets.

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
        stop_below: ``(K,)`` a column whose gap falls below its value stops there (checked
            every few look-ahead steps): its gap is then some value below ``stop_below``, not
            its minimum, and its distance to the goal nan. None: every column runs the
            whole horizon. The other columns' results are exactly as without it. With
            ``reach``, a column stops once either gap is below it.
        reach: ``(2, T + 1, R, N, 3)`` centres and ``(2, T + 1, R, N)`` radii of two balls
            per intruder and look-ahead step ``0 … T`` (``T`` ≤ the horizon) whose
            intersection holds every position the intruder can reach
            (:func:`skyshield.safety.reach.reachable_sets`); None: none.

    Returns:
        ``(K,)`` the smallest ``|P − O_n| − R_n − spread − growth · t`` (+inf if no intruder
        is trusted at any step), ``(K,)`` the distance to the goal after the horizon, and
        ``(K,)`` the smallest gap to the reachable sets over their ``T`` steps (+inf without
        ``reach``).
    """
    horizon = centres.shape[0] - 1
    n_obs = centres.shape[2]
    f64 = np.float64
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
        *shapes(axes, exponents),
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
        _flow_constants(constants),
        _limit_constants(constants),
        float(constants.dt),
        np.full(position.shape[0], -np.inf)
        if stop_below is None
        else np.ascontiguousarray(np.broadcast_to(stop_below, (position.shape[0],)), f64),
        np.zeros((2, 1, 1, 1, 3)) if reach is None else np.ascontiguousarray(reach[0], f64),
        np.zeros((2, 1, 1, 1)) if reach is None else np.ascontiguousarray(reach[1], f64),
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _held_commands(
    position,
    direction,
    wanted,
    row,
    drift,
    steps,
    k,
    centres,
    spread,
    trusted,
    radii,
    growth,
    reach_centres,
    reach_radius,
    goal,
):
    """The body of :func:`held_command_gaps`: one column at a time, every step."""
    columns = position.shape[0]
    n = radii.shape[0]
    dt = k[8]
    reach_steps = reach_centres.shape[1] - 1
    worst = np.full(columns, np.inf)
    remaining = np.empty(columns)
    for c in range(columns):
        r = row[c]
        x, y, z = position[c, 0], position[c, 1], position[c, 2]
        px, py, pz = direction[c, 0], direction[c, 1], direction[c, 2]
        lowest = np.inf
        for step in range(1, steps + 1):
            applied, px, py, pz = _limit(wanted[c, 0], wanted[c, 1], wanted[c, 2], px, py, pz, k)
            x += (applied * px + drift[step - 1, r, 0]) * dt
            y += (applied * py + drift[step - 1, r, 1]) * dt
            z += (applied * pz + drift[step - 1, r, 2]) * dt
            for j in range(n):
                if step <= trusted[r, j]:
                    ox = x - centres[step, r, j, 0]
                    oy = y - centres[step, r, j, 1]
                    oz = z - centres[step, r, j, 2]
                    gap = math.sqrt(ox * ox + oy * oy + oz * oz) - radii[j]
                    gap -= spread[step, r, j] + growth * step * dt
                    lowest = min(lowest, gap)
                if step <= reach_steps:
                    bound = _reach_gap(x, y, z, reach_centres, reach_radius, step, r, j)
                    lowest = min(lowest, bound - radii[j])
        worst[c] = lowest
        gx, gy, gz = x - goal[0], y - goal[1], z - goal[2]
        remaining[c] = math.sqrt(gx * gx + gy * gy + gz * gz)
    return worst, remaining


def held_command_gaps(
    position: np.ndarray,
    direction: np.ndarray,
    wanted: np.ndarray,
    row: np.ndarray,
    goal: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
    constants: IFDSConstants,
    *,
    spread: np.ndarray | None = None,
    trusted: np.ndarray | None = None,
    growth: float = 0.0,
    drift: np.ndarray | None = None,
    reach: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``K`` columns (a UAV and a velocity command held ``H`` steps through the kinematic
    limits): each one's worst-case gap and its distance to the goal at the end — the
    escape search's scoring (:mod:`skyshield.safety.escape`), compiled.

    Args:
        position, direction: ``(K, 3)`` believed position and unit direction of flight.
        wanted: ``(K, 3)`` the velocity each column commands.
        row: ``(K,)`` the forecast row (the UAV) of each column.
        goal: ``(3,)``.
        centres: ``(H + 1, R, N, 3)`` the intruders' forecast positions.
        radii: ``(N,)`` protection radii.
        spread, trusted, growth, drift: as :func:`clearance_rollout`'s.
        reach: as :func:`clearance_rollout`'s (``T`` ≤ ``H``).

    Returns:
        ``(K,)`` the smallest of the gap on the forecast over ``1 … H`` and the gap to the
        reachable sets over ``1 … T`` (+inf if nothing constrains), and ``(K,)`` the
        distance to the goal after ``H`` steps.
    """
    horizon = centres.shape[0] - 1
    r, n = centres.shape[1], centres.shape[2]
    if spread is None:
        spread = np.zeros((horizon + 1, r, n))
    if trusted is None:
        trusted = np.full((r, n), horizon, dtype=np.int64)
    if drift is None:
        drift = np.zeros((horizon, r, 3))
    if reach is None:
        reach = (np.zeros((2, 1, r, n, 3)), np.zeros((2, 1, r, n)))
    k = np.append(_limit_constants(constants), constants.dt)
    return _held_commands(
        np.ascontiguousarray(position, dtype=np.float64),
        np.ascontiguousarray(direction, dtype=np.float64),
        np.ascontiguousarray(wanted, dtype=np.float64),
        np.ascontiguousarray(row, dtype=np.int64),
        np.ascontiguousarray(drift[:horizon], dtype=np.float64),
        horizon,
        k,
        np.ascontiguousarray(centres, dtype=np.float64),
        np.ascontiguousarray(spread[: horizon + 1], dtype=np.float64),
        np.ascontiguousarray(trusted, dtype=np.int64),
        np.ascontiguousarray(radii, dtype=np.float64),
        float(growth),
        np.ascontiguousarray(reach[0], dtype=np.float64),
        np.ascontiguousarray(reach[1], dtype=np.float64),
        np.ascontiguousarray(goal, dtype=np.float64),
    )
