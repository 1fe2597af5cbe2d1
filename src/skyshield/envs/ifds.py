"""Batched interfered fluid dynamical system (IFDS), paper §2 and Appendix A.

Every function here works on a batch of ``B`` UAVs and ``N`` obstacles at once, with no
Python loop over either. Arrays are **component-first** (structure of arrays): a batch of
positions is ``(3, B)``, obstacle centres and velocities are ``(3, N, B)``, per-obstacle
scalars ``(N, B)`` and shapes ``(3, N, 1)``. Sums over components and over obstacles are
then sums over leading axes, which NumPy vectorises across the batch (a reduction over a
trailing axis of length 3 is an order of magnitude slower). The arithmetic is float64,
except ``exp``, ``log``, ``cos`` and ``sin``, which are evaluated in float32 (relative error
≈ 1e-7): NumPy vectorises float32 transcendentals with AVX2 but runs float64 ones one by one,
so this is several times faster and far below any physical effect.

This NumPy kernel is the readable reference and the test oracle. The simulator steps with its
compiled twin, :mod:`skyshield.envs.ifds_jit` (Numba), and takes this one inside
``ifds_jit.disabled()``.

The flow (eqs 1–3):

    u    = −C (P − P_d) / |P − P_d|                                   (1)
    ū    = M̄ (u − v_obs) + v_obs                                      (2)
    P   ← P + ū ΔT                                                    (3)

with the disturbance matrix M̄ = Σ_n w_n M_n (A2), the weights w_n of A3, the superquadric
Γ_n of A1, its gradient t_n (A4), the tangent h_n = cos ϑ ĥ1 + sin ϑ ĥ2 (A5, A6), the
modulation of ρ_n, σ_n (A8), and the obstacle-velocity term v_obs (A9). M̄ is never formed
as a matrix: ``M_n x = x − t (tᵀx) / (|Γ|^{1/ρ} tᵀt) + h (tᵀx) / (|Γ|^{1/σ} |h||t|)`` (A7)
is applied to the vector directly.

Numerical guards (docs/environment.md):

* ``|Γ|^{1/ρ}`` is computed as ``exp(clip(log Γ / ρ, ±POWER_LOG_CLIP))``;
* the distances in A8 are floored at ``DISTANCE_FLOOR`` and ``log(ρ_n/ρ0)`` at ``LOG_RHO_FLOOR``;
* the A3 weights use ``max(Γ − 1, GAMMA_GAP_FLOOR)``, so they are non-negative and sum to
  1 even when Γ → 1 or the UAV is inside an obstacle (see :func:`obstacle_weights`);
* when the UAV is straight above or below an obstacle centre (``h1 = 0``) the tangent basis
  falls back to ``ĥ1 = x̂``; ``ĥ2 = t̂ × ĥ1`` always (this equals ``h2/|h2|`` of A5);
* at the obstacle centre (``t = 0``) both correction terms vanish (M_n = I).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

DISTANCE_FLOOR = 1e-3
LOG_RHO_FLOOR = -30.0
POWER_LOG_CLIP = 50.0
GAMMA_GAP_FLOOR = 1e-12
GAMMA_FLOOR = 1e-300
_TINY = 1e-12
_F32_LOG_RANGE = (1e-30, 1e30)


def _exp(x: np.ndarray) -> np.ndarray:
    """``exp`` in float32 for arguments in [−80, 80] (callers clip), returned as float64."""
    return np.exp(x.astype(np.float32)).astype(np.float64)


def _log(x: np.ndarray) -> np.ndarray:
    """``log`` in float32 of ``x`` clipped to [1e-30, 1e30], returned as float64."""
    return np.log(np.clip(x, *_F32_LOG_RANGE).astype(np.float32)).astype(np.float64)


@dataclass(frozen=True)
class IFDSConstants:
    """Physical constants of the flow and of the UAV (docs/environment.md).

    Attributes:
        attraction: C of eq 1, speed of the attractive flow towards the goal.
        upsilon: Υ of eq A9, decay of the obstacle-velocity term with Γ.
        dt: ΔT of eq 3, integration step in seconds.
        max_speed: the commanded speed is clamped to this value.
        kinematic_limits: apply the heading/climb-rate limits below.
        max_turn_deg: largest change of heading, and of climb angle, in one step.
        min_climb_deg: lowest climb angle (dive limit).
        max_climb_deg: highest climb angle. The paper's +100° is above the vertical
            (+90°), so this bound never binds; it is kept for fidelity.
    """

    attraction: float = 1.0
    upsilon: float = 8.0
    dt: float = 0.1
    max_speed: float = 5.0
    kinematic_limits: bool = True
    max_turn_deg: float = 10.0
    min_climb_deg: float = -75.0
    max_climb_deg: float = 100.0

    def __post_init__(self) -> None:
        from skyshield.errors import ConfigError

        for name in ("attraction", "upsilon", "dt", "max_speed", "max_turn_deg"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"physics.{name}: must be positive, got {getattr(self, name)}")
        if self.max_turn_deg > 180.0:
            raise ConfigError(f"physics.max_turn_deg: must be ≤ 180, got {self.max_turn_deg}")
        if not -90.0 <= self.min_climb_deg < min(self.max_climb_deg, 90.0):
            raise ConfigError(
                "physics.min_climb_deg: must be in [-90, min(max_climb_deg, 90)), "
                f"got {self.min_climb_deg}"
            )


class ObstacleGeometry(NamedTuple):
    """Γ_n, ∇Γ_n and the surface distance d(P, O_n) at one batch of positions."""

    gamma: np.ndarray  # (N, B)
    grad: np.ndarray  # (3, N, B)
    surface_distance: np.ndarray  # (N, B)
    centre_distance: np.ndarray  # (N, B), |P − O_n|


def obstacle_geometry(
    position: np.ndarray, centres: np.ndarray, axes: np.ndarray, exponents: np.ndarray
) -> ObstacleGeometry:
    """Γ (A1), its gradient (A4) and the radial surface distance at ``position``.

    Args:
        position: ``(3, B)`` evaluation points.
        centres: ``(3, N, B)`` obstacle centres.
        axes: ``(3, N, 1)`` semi-axes (ă, b̆, c̆).
        exponents: ``(3, N, 1)`` exponents (p̆, q̆, r̆); all ones is an ellipsoid.
    """
    offset = position[:, None, :] - centres
    gamma, grad = superquadric(offset, axes, exponents)
    radius = _norm(offset)
    surface = radial_surface_distance(offset, axes, exponents, gamma, radius)
    return ObstacleGeometry(gamma, grad, surface, radius)


def _is_ellipsoid(exponents: np.ndarray) -> bool:
    return bool(np.all(exponents == 1.0))


def _norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the leading (component) axis."""
    return np.sqrt(np.einsum("i...,i...->...", v, v))


def superquadric(
    offset: np.ndarray, axes: np.ndarray, exponents: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Superquadric Γ_n (eq A1) and its gradient t_n = ∇Γ_n (eq A4).

    ``Γ = Σ_j |(x_j − x0_j) / a_j|^{2 p_j}``; Γ = 1 on the surface, < 1 inside.

    Args:
        offset: ``(3, N, B)`` positions relative to the centres, ``P − O_n``.
        axes, exponents: ``(3, N, 1)`` shapes.

    Returns:
        ``gamma`` ``(N, B)`` and ``grad`` ``(3, N, B)``.
    """
    scaled = offset / axes
    if _is_ellipsoid(exponents):
        return np.einsum("inb,inb->nb", scaled, scaled), scaled * (2.0 / axes)
    magnitude = np.abs(scaled)
    gamma = (magnitude ** (2.0 * exponents)).sum(axis=0)
    grad = 2.0 * exponents / axes * np.sign(scaled) * magnitude ** (2.0 * exponents - 1.0)
    return gamma, grad


def radial_surface_distance(
    offset: np.ndarray,
    axes: np.ndarray,
    exponents: np.ndarray,
    gamma: np.ndarray,
    radius: np.ndarray | None = None,
    newton_steps: int = 4,
) -> np.ndarray:
    """Distance to the obstacle surface along the ray from the centre, d(P, O_n) of eq A8.

    For a sphere this is exactly ``|P − O| − R``; for an ellipsoid it is exact along the ray
    (Γ is homogeneous of degree 2, so the surface point is at scale Γ^{-1/2}); for other
    superquadrics the scale ``s`` with Γ(O + s(P − O)) = 1 comes from a few Newton steps on
    ``log s`` (the function is convex, and the start point makes the iteration monotone).
    Negative inside the obstacle. ``radius`` is ``|P − O_n|`` if the caller has it.

    Returns:
        ``(N, B)`` signed radial distances.
    """
    if radius is None:
        radius = _norm(offset)
    if _is_ellipsoid(exponents):
        return radius - radius / np.sqrt(np.maximum(gamma, GAMMA_FLOOR))
    log_gamma = np.log(np.maximum(gamma, GAMMA_FLOOR))
    two_p = 2.0 * exponents  # (3, N, 1)
    log_terms = two_p * np.log(np.maximum(np.abs(offset / axes), GAMMA_FLOOR))  # (3, N, B)
    log_s = np.where(
        log_gamma >= 0.0, -log_gamma / two_p.max(axis=0), -log_gamma / two_p.min(axis=0)
    )
    for _ in range(newton_steps):
        shifted = log_terms + two_p * log_s
        peak = shifted.max(axis=0)
        weights = np.exp(shifted - peak)
        total = weights.sum(axis=0)
        slope = (two_p * weights).sum(axis=0) / total
        log_s = log_s - (np.log(total) + peak) / slope
    return radius * (1.0 - np.exp(np.clip(log_s, -POWER_LOG_CLIP, POWER_LOG_CLIP)))


def obstacle_weights(gamma: np.ndarray) -> np.ndarray:
    """Multi-obstacle weights w_n (eq A3), normalised to sum to 1.

    ``w_n ∝ Π_{i≠n} g_i / (g_i + g_n)`` with ``g = max(Γ − 1, GAMMA_GAP_FLOOR)``. The product
    is taken over all ``i`` (the ``i = n`` factor is ½ for every ``n`` and cancels in the
    normalisation). Each factor is in (0, 1], and for the obstacle with the smallest ``g``
    each is ≥ ½, so the normaliser is ≥ 2^{1−N}: no overflow, no 0/0. With one obstacle
    w = 1, as A3 says.

    Args:
        gamma: ``(N, B)``.

    Returns:
        ``(N, B)`` non-negative weights summing to 1 over obstacles.
    """
    gap = np.maximum(gamma - 1.0, GAMMA_GAP_FLOOR)
    # ratio[i, n, b] = g_i / (g_i + g_n)
    product = (gap[:, None, :] / (gap[:, None, :] + gap[None, :, :])).prod(axis=0)
    return product / product.sum(axis=0)


def tangent_direction(grad: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Unit tangent h_n = cos ϑ ĥ1 + sin ϑ ĥ2 on the plane orthogonal to t_n (A5, A6).

    ``ĥ1 = [Γ_y, −Γ_x, 0] / s`` with ``s = |(Γ_x, Γ_y)|``, and ``ĥ2 = t̂ × ĥ1
    = [Γ_x Γ_z, Γ_y Γ_z, −s²] / (s |t|)``, the normalised h2 of A5. Straight above or below
    the centre (``s = 0``) ĥ1 falls back to x̂, so ``ĥ2 = t̂ × x̂ = (0, t̂_z, −t̂_y)``.

    Args:
        grad: ``(3, N, B)`` gradients t_n.
        theta: ``(B,)`` direction coefficient ϑ in radians.

    Returns:
        ``(3, N, B)`` unit vectors (``(cos ϑ, 0, 0)`` at the centre, where t = 0).
    """
    gx, gy, gz = grad
    s = np.sqrt(gx * gx + gy * gy)
    t = np.maximum(np.sqrt(s * s + gz * gz), _TINY)
    angle = theta.astype(np.float32)  # float32 trigonometry is vectorised (see module doc)
    cos, sin = np.cos(angle).astype(np.float64), np.sin(angle).astype(np.float64)
    a = cos / np.maximum(s, _TINY)
    b = sin * gz / (np.maximum(s, _TINY) * t)
    h = np.empty_like(grad)
    np.multiply(a, gy, out=h[0])
    h[0] += b * gx
    np.multiply(b, gy, out=h[1])
    h[1] -= a * gx
    np.multiply(-sin, s / t, out=h[2])
    degenerate = s <= _TINY * t
    if degenerate.any():  # rare: exactly above/below a centre
        n, k = np.nonzero(degenerate)
        h[0, n, k] = cos[k]
        h[1, n, k] = sin[k] * gz[n, k] / t[n, k]
        h[2, n, k] = -sin[k] * gy[n, k] / t[n, k]
    return h


def _inverse_gain(goal_distance: np.ndarray, surface_distance: np.ndarray) -> np.ndarray:
    """``exp(1/(d(P,P_d) d(P,O_n)) − 1)``, so that ``1/ρ_n = this / ρ0`` (eq A8).

    Both distances are floored at ``DISTANCE_FLOOR`` and the exponent is capped at
    ``-LOG_RHO_FLOOR``, i.e. ρ_n ≥ ρ0 e^{LOG_RHO_FLOOR}.
    """
    product = np.maximum(goal_distance, DISTANCE_FLOOR) * np.maximum(
        surface_distance, DISTANCE_FLOOR
    )
    return _exp(np.minimum(1.0 / product - 1.0, -LOG_RHO_FLOOR))


def _gamma_power(log_gamma_over_rho: np.ndarray) -> np.ndarray:
    """``|Γ|^{1/ρ} = exp(log Γ / ρ)``, clipped in log space to ±POWER_LOG_CLIP."""
    return _exp(np.minimum(np.maximum(log_gamma_over_rho, -POWER_LOG_CLIP), POWER_LOG_CLIP))


def ifds_velocity(
    position: np.ndarray,
    goal: np.ndarray,
    centres: np.ndarray,
    velocities: np.ndarray,
    axes: np.ndarray,
    exponents: np.ndarray,
    rho0: np.ndarray,
    sigma0: np.ndarray,
    theta: np.ndarray,
    constants: IFDSConstants,
    geometry: ObstacleGeometry | None = None,
) -> np.ndarray:
    """The IFDS velocity ū(P) of eq 2 for a batch of UAVs, before speed and kinematic limits.

    Args:
        position: ``(3, B)`` position at which the flow is evaluated (the believed one).
        goal: ``(3, B)`` or ``(3, 1)`` goal positions P_d.
        centres, velocities: ``(3, N, B)`` obstacle centres O_n and velocities V_n.
        axes, exponents: ``(3, N, 1)`` obstacle shapes (eq A1).
        rho0, sigma0, theta: ``(B,)`` the policy's action (ρ0, σ0, ϑ).
        constants: physical constants.
        geometry: :func:`obstacle_geometry` at ``position``, if the caller has it.

    Returns:
        ``(3, B)`` velocity ū.
    """
    to_goal = position - goal
    goal_distance = _norm(to_goal)
    u = to_goal * (-constants.attraction / np.maximum(goal_distance, _TINY))  # (1)

    if geometry is None:
        geometry = obstacle_geometry(position, centres, axes, exponents)
    gamma, grad, surface_distance, _ = geometry
    w = obstacle_weights(gamma)  # (A3)
    decay = _exp(np.maximum(gamma * (-1.0 / constants.upsilon), -80.0))
    v_obs = np.einsum("nb,inb->ib", w * decay, velocities)  # (A9)
    x = u - v_obs

    t_sq = np.einsum("inb,inb->nb", grad, grad)
    w_t_dot_x = w * np.einsum("inb,ib->nb", grad, x)  # (N, B)
    log_gamma = _log(gamma)
    scaled_log = log_gamma * _inverse_gain(goal_distance, surface_distance)  # (A8)
    normal_power = _gamma_power(scaled_log / rho0)
    tangent_power = _gamma_power(scaled_log / sigma0)
    h = tangent_direction(grad, theta)
    # (A7): M_n x − x = −t (tᵀx)/(Γ^{1/ρ} tᵀt) + h (tᵀx)/(Γ^{1/σ} |h||t|), with |h| = 1.
    normal = w_t_dot_x / (normal_power * np.maximum(t_sq, _TINY * _TINY))
    tangent = w_t_dot_x / (tangent_power * np.maximum(np.sqrt(t_sq), _TINY))
    correction = np.einsum("nb,inb->ib", normal, grad) - np.einsum("nb,inb->ib", tangent, h)
    return x - correction + v_obs  # (2), with M̄ = Σ w_n M_n (A2)


def _rotate_towards(prev_c, prev_s, cmd_c, cmd_s, cos_max: float, sin_max: float):
    """Turn the unit 2D vector ``prev`` towards the unit vector ``cmd`` by at most an angle.

    Trigonometry-free: the angle between them has cosine ``prev·cmd`` and the sign of its
    sine is that of ``prev × cmd``; past the limit, ``prev`` is rotated by exactly the limit
    towards ``cmd`` (anticlockwise on an exact reversal).
    """
    within = prev_c * cmd_c + prev_s * cmd_s >= cos_max
    side = np.copysign(sin_max, prev_c * cmd_s - prev_s * cmd_c + 0.0)
    rot_c = prev_c * cos_max - prev_s * side
    rot_s = prev_s * cos_max + prev_c * side
    return np.where(within, cmd_c, rot_c), np.where(within, cmd_s, rot_s)


def limit_velocity(
    velocity: np.ndarray, previous_direction: np.ndarray, constants: IFDSConstants
) -> tuple[np.ndarray, np.ndarray]:
    """Clamp the speed and apply the kinematic limits (docs/environment.md).

    The speed is clamped to ``max_speed``. With ``kinematic_limits`` on, the heading ψ and the
    climb angle γ may change by at most ``max_turn_deg`` from the previous direction of flight,
    and γ stays within ``[min_climb_deg, max_climb_deg]`` (γ ≤ 90° by construction, so the
    paper's +100° never binds). Angles are handled as unit vectors (cos, sin), without
    trigonometric calls. Where the commanded heading is undefined (vertical or zero velocity)
    the previous one is kept; where the previous one is undefined the commanded one is taken.

    Args:
        velocity: ``(3, B)`` commanded velocity ū.
        previous_direction: ``(3, B)`` unit direction of flight of the previous step.
        constants: limits.

    Returns:
        The applied velocity ``(3, B)`` and the new unit direction of flight ``(3, B)``.
    """
    speed = _norm(velocity)
    applied = np.minimum(speed, constants.max_speed)
    unit = velocity / np.maximum(speed, _TINY)
    if not constants.kinematic_limits:
        direction = np.where(speed > _TINY, unit, previous_direction)
        return direction * applied, direction
    ux, uy, uz = unit
    px, py, pz = previous_direction
    cmd_h = np.sqrt(ux * ux + uy * uy)  # cos γ_cmd
    prev_h = np.sqrt(px * px + py * py)  # cos γ_prev
    cmd_cx, cmd_sy = ux / np.maximum(cmd_h, _TINY), uy / np.maximum(cmd_h, _TINY)
    prev_cx, prev_sy = px / np.maximum(prev_h, _TINY), py / np.maximum(prev_h, _TINY)
    cmd_bad, prev_bad = cmd_h <= _TINY, prev_h <= _TINY
    if cmd_bad.any() or prev_bad.any():  # rare: vertical or zero velocity
        # neither defined: head along x̂
        cmd_cx = np.where(cmd_bad, np.where(prev_bad, 1.0, prev_cx), cmd_cx)
        cmd_sy = np.where(cmd_bad, np.where(prev_bad, 0.0, prev_sy), cmd_sy)
        prev_cx = np.where(prev_bad, cmd_cx, prev_cx)
        prev_sy = np.where(prev_bad, cmd_sy, prev_sy)
        zero = speed <= _TINY
        cmd_h, uz = np.where(zero, prev_h, cmd_h), np.where(zero, pz, uz)
    step = np.deg2rad(constants.max_turn_deg)
    cos_step, sin_step = float(np.cos(step)), float(np.sin(step))
    head_c, head_s = _rotate_towards(prev_cx, prev_sy, cmd_cx, cmd_sy, cos_step, sin_step)
    climb_c, climb_s = _rotate_towards(prev_h, pz, cmd_h, uz, cos_step, sin_step)
    low = np.deg2rad(constants.min_climb_deg)
    high = np.deg2rad(min(constants.max_climb_deg, 90.0))
    outside = (climb_s < np.sin(low)) | (climb_s > np.sin(high))
    if outside.any():
        bound = np.where(climb_s < np.sin(low), low, high)
        climb_c = np.where(outside, np.cos(bound), climb_c)
        climb_s = np.where(outside, np.sin(bound), climb_s)
    direction = np.stack([climb_c * head_c, climb_c * head_s, climb_s])
    return direction * applied, direction
