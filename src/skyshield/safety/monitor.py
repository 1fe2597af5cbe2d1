"""The safety monitor: the separation a choice of IFDS parameters would give, predicted.

:func:`predict_clearance` rolls the project's own IFDS kernel (eqs 1–3 and the kinematic
limits, :mod:`skyshield.envs.ifds`) forward ``horizon`` steps from the believed position and
direction of flight, for each candidate action of each UAV, all in one batch, against a
:class:`Forecast` of the intruders. It returns the smallest predicted gap ``|P − O_n| − R_n``
to any protection sphere over the horizon — the quantity the conflict metrics score, on the
believed world instead of the true one.

The forecast comes from the intruders' reports alone (never from the scenario's paths):

* :func:`extrapolate` — straight lines at the reported velocity (the default of
  :func:`predict_clearance`), or constant accelerations estimated from successive reports;
* :class:`HarmonicTracker` — a track model fitted to the last reports of each intruder: per
  axis a constant, a linear drift and one harmonic, ``c + v τ + A cos ωτ + B sin ωτ``, with
  the frequency ω from the reported velocities (a least-squares Prony estimate) and the rest
  by linear least squares. It is exact for straight lines, circles, orbits and the library's
  weaving paths once it has a few reports, and knows nothing of a manoeuvre it has not yet
  seen (a reversal): docs/safety.md says what that costs;
* :class:`ReportTracker` — the same model fitted to the raw reports at their times of
  validity, for stale, periodic reports (a scenario with sensors), ω by a grid and a
  golden-section search.

The rollout itself is compiled (:mod:`skyshield.envs.ifds_jit`); ``reference=True`` rolls
the NumPy kernel instead.

The prediction is exact when the believed position is the true one and the forecast is the
intruders' true motion (tested against the simulator for straight lines); otherwise its error
is that of the forecast, which is why the shield keeps a margin.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from skyshield.envs.ifds import ifds_velocity, limit_velocity
from skyshield.envs.ifds_jit import clearance_rollout
from skyshield.envs.simulator import ACT_DIM, NavigationData, action_to_params
from skyshield.envs.surveillance import extrapolate_track, track_acceleration
from skyshield.safety.reach import ReachableSets


class Forecast(NamedTuple):
    """The intruders' predicted motion at look-ahead steps ``0 … H`` (step 0: the latest
    reports).

    Attributes:
        centres: ``(H + 1, B, N, 3)`` predicted positions.
        velocities: ``(H + 1, B, N, 3)`` predicted velocities (the flow's obstacle term).
        spread: ``(H + 1, B, N)`` metres the intruder may be away from its predicted position
            (the forecast's own error bound: the protection sphere grows by it), or None (0).
        steps: ``(B, N)`` look-ahead steps the forecast is trusted for: beyond them the
            intruder is not predicted at all (no constraint), or None (all ``H``).
        picture_centres, picture_velocities: ``(H + 1, B, N, 3)`` the onboard picture the
            flow field will read at each look-ahead step (:class:`PicturePredictor`: stale
            reports extrapolated as the onboard tracker does), where it differs from the
            intruders' motion; None: the flow reads ``centres`` and ``velocities``.
        sensed_range: with a picture, the range (m) within which the flow reads the
            intruders' motion instead (the onboard sensor's cross-check); 0: nowhere.
    """

    centres: np.ndarray
    velocities: np.ndarray
    spread: np.ndarray | None = None
    steps: np.ndarray | None = None
    picture_centres: np.ndarray | None = None
    picture_velocities: np.ndarray | None = None
    sensed_range: float = 0.0

    @property
    def horizon(self) -> int:
        return self.centres.shape[0] - 1


def extrapolate(
    nav: NavigationData, horizon: int, accelerations: np.ndarray | None = None
) -> Forecast:
    """The intruders flown on from their latest reports: straight lines at the reported
    velocity, or with constant ``(B, N, 3)`` ``accelerations``."""
    t = np.arange(horizon + 1)[:, None, None, None] * nav.constants.dt
    accel = np.zeros_like(nav.velocities) if accelerations is None else accelerations
    centres = nav.centres + nav.velocities * t + 0.5 * accel * t * t
    return Forecast(centres, nav.velocities + accel * t)


class HarmonicTracker:
    """A per-axis ``c + v τ + A cos ωτ + B sin ωτ`` track model of every intruder, fitted to
    its last ``window`` reports (see the module docstring).

    Args:
        window: reports per fit (30: 3 s at ΔT = 0.1).
        max_jump: a velocity change larger than this between successive reports (m/s; 1.0
            is 10 m/s² at ΔT = 0.1, above any intruder of the path library) is no smooth
            motion — a reversal, a new episode: that intruder's history restarts there.
        max_offset: so is a report farther than this (m) from where the previous one's
            velocity, averaged with its own, puts it (a new track, a re-acquired one).
        min_reports: reports needed before a harmonic is fitted (before: the drift alone).
        max_frequency: the largest ω fitted (rad/s); a larger estimate is taken as noise.
        tolerance: the largest residual (m, and m/s for the velocities) of a fit that
            explains its reports: :attr:`explained` after each ``forecast``.

    ``update(nav)`` once per step with the step's navigation data, then ``forecast(h)``;
    ``explained`` then says, per intruder, whether the model fits its history to within
    ``tolerance`` over at least ``min_reports`` reports (it does not for a younger track,
    for reports that are themselves a coarse extrapolation of stale messages, or
    for noisy ones: the caller should then not trust the forecast far).
    """

    def __init__(
        self,
        window: int = 30,
        max_jump: float = 1.0,
        max_offset: float = 0.5,
        min_reports: int = 5,
        max_frequency: float = 5.0,
        tolerance: float = 0.01,
    ) -> None:
        if window < 2 or min_reports < 4 or min_reports > window:
            raise ValueError("HarmonicTracker needs window ≥ 2 and 4 ≤ min_reports ≤ window")
        self.window = int(window)
        self.max_jump = float(max_jump)
        self.max_offset = float(max_offset)
        self.min_reports = int(min_reports)
        self.max_frequency = float(max_frequency)
        self.tolerance = float(tolerance)
        self.reset()

    def reset(self) -> None:
        self.positions: np.ndarray | None = None  # (W, B, N, 3), oldest first
        self.velocities: np.ndarray | None = None
        self.count: np.ndarray | None = None  # (B, N) reports in the current history
        self.explained: np.ndarray | None = None  # (B, N) after forecast
        self.dt = 0.1

    def update(self, nav: NavigationData) -> None:
        """Append the step's reports (a new batch shape starts every history anew)."""
        centres, velocities = nav.centres, nav.velocities
        self.dt = nav.constants.dt
        if self.positions is None or self.positions.shape[1:] != centres.shape:
            w = self.window
            self.positions = np.repeat(centres[None], w, axis=0)
            self.velocities = np.repeat(velocities[None], w, axis=0)
            self.count = np.ones(centres.shape[:2], dtype=np.int64)
            return
        assert self.velocities is not None and self.count is not None
        expected = self.positions[-1] + 0.5 * (self.velocities[-1] + velocities) * self.dt
        jumped = (np.abs(velocities - self.velocities[-1]).max(axis=2) > self.max_jump) | (
            np.abs(centres - expected).max(axis=2) > self.max_offset
        )
        self.positions = np.concatenate([self.positions[1:], centres[None]])
        self.velocities = np.concatenate([self.velocities[1:], velocities[None]])
        self.count = np.where(jumped, 1, np.minimum(self.count + 1, self.window))

    def frequencies(self) -> np.ndarray:
        """``(B, N, 3)`` the fitted ω per intruder and axis (0: no harmonic)."""
        assert self.velocities is not None and self.count is not None
        w = self.window
        valid = np.arange(w)[:, None, None] >= (w - self.count)[None]  # (W, B, N)
        # First differences of the reported velocities remove the drift; a sampled
        # harmonic then obeys e[j+1] + e[j−1] = 2 cos(ω ΔT) e[j] (Prony), solved by least
        # squares over the window's interior differences.
        e = np.diff(self.velocities, axis=0)
        pair = (valid[1:] & valid[:-1])[..., None]
        inner = pair[1:-1] & pair[2:] & pair[:-2]
        mid = np.where(inner, e[1:-1], 0.0)
        num = (mid * (e[2:] + e[:-2])).sum(axis=0)
        den = (mid * mid).sum(axis=0)
        enough = (self.count >= self.min_reports)[..., None] & (den > 1e-12)
        cos_step = np.clip(num / np.where(enough, den, 1.0) / 2.0, -1.0, 1.0)
        omega = np.arccos(cos_step) / self.dt
        return np.where(enough & (omega <= self.max_frequency), omega, 0.0)

    @staticmethod
    def _basis(omega: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity regressors ``(…, 4)`` at times ``tau`` (broadcast with
        ``omega``): 1, τ, (1 − cos ωτ)/ω², (ωτ − sin ωτ)/ω³ — the span of 1, τ, cos, sin for
        ω > 0, well conditioned as ω → 0 (where it tends to a cubic)."""
        small = omega < 1e-3
        w = np.where(small, 1.0, omega)
        wt = w * tau
        c2 = np.where(small, tau**2 / 2.0, (1.0 - np.cos(wt)) / w**2)
        c3 = np.where(small, tau**3 / 6.0, (wt - np.sin(wt)) / w**3)
        d2 = np.where(small, tau, np.sin(wt) / w)
        d3 = np.where(small, tau**2 / 2.0, (1.0 - np.cos(wt)) / w**2)
        one, zero = np.ones_like(c2), np.zeros_like(c2)
        tau = np.broadcast_to(tau, c2.shape)
        return np.stack([one, tau, c2, c3], axis=-1), np.stack([zero, one, d2, d3], axis=-1)

    def _evaluate(
        self, omega: np.ndarray, theta: np.ndarray, horizon: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The fitted model ``theta`` ``(B, N, 3, 4)`` at look-ahead steps ``0 … horizon``:
        :meth:`_basis` term by term, without forming the ``(H + 1, B, N, 3, 4)`` regressors."""
        tau = np.arange(horizon + 1)[:, None, None, None] * self.dt
        small = omega < 1e-3
        w = np.where(small, 1.0, omega)
        wt = w * tau
        cos, sin = np.cos(wt), np.sin(wt)
        c2 = np.where(small, tau**2 / 2.0, (1.0 - cos) / w**2)
        c3 = np.where(small, tau**3 / 6.0, (wt - sin) / w**3)
        d2 = np.where(small, tau, sin / w)
        t0, t1, t2, t3 = np.moveaxis(theta, -1, 0)
        centres = t0 + t1 * tau + t2 * c2 + t3 * c3
        velocities = t1 + t2 * d2 + t3 * c2  # d3 = c2
        return centres, velocities

    def forecast(self, horizon: int) -> Forecast:
        """The fitted tracks flown on ``horizon`` steps, anchored at the latest reports."""
        if self.positions is None or self.velocities is None or self.count is None:
            raise ValueError("HarmonicTracker.forecast before any update")
        w = self.window
        omega = self.frequencies()
        harmonic = omega > 0.0
        valid = (np.arange(w)[:, None, None] >= (w - self.count)[None])[..., None]
        tau = (np.arange(w) - (w - 1))[:, None, None, None] * self.dt  # (W, 1, 1, 1)
        xp, xv = self._basis(omega[None], tau)  # (W, B, N, 3, 4)
        # Without a harmonic, the drift alone (a straight line is then exact).
        keep = np.where(harmonic[..., None], 1.0, np.array([1.0, 1.0, 0.0, 0.0]))
        weight = np.where(valid, 1.0, 0.0)[..., None] * keep
        x = np.concatenate([xp, xv]) * np.concatenate([weight, weight])
        y = np.concatenate([self.positions, self.velocities])
        normal = np.einsum("kbnai,kbnaj->bnaij", x, x) + np.eye(4) * (1.0 - keep[..., None])
        normal = normal + np.eye(4) * 1e-12
        theta = np.linalg.solve(normal, np.einsum("kbnai,kbna->bnai", x, y)[..., None])[..., 0]
        rows = np.concatenate([valid, valid])
        residual = np.where(rows, np.einsum("kbnai,bnai->kbna", x, theta) - y, 0.0)
        fits = np.abs(residual).max(axis=(0, 3)) <= self.tolerance
        self.explained = fits & (self.count >= self.min_reports)
        centres, velocities = self._evaluate(omega, theta, horizon)
        # Anchored at the latest report: the fit's residual there is not carried forward.
        centres += self.positions[-1] - centres[0]
        velocities += self.velocities[-1] - velocities[0]
        return Forecast(centres, velocities)


class ReportTracker:
    """The same track model fitted to the raw reports, for stale, periodic ones
    (``nav.reports``: a scenario with a sensor model).

    There the onboard picture extrapolates each report piecewise, which the per-step fit of
    :class:`HarmonicTracker` cannot explain. This tracker keeps each intruder's last
    ``window`` distinct reports with their times of validity and fits, per axis,
    ``c + v τ + A cos ωτ + B sin ωτ`` to their positions and velocities: ω by a grid over
    ``[0, max_frequency]`` (step ``grid_step``) refined by golden-section search on the
    squared residual, the rest by linear least squares. Exact reports of a path of the
    family are then fitted to rounding whatever its frequency, and the model is flown on
    from the latest report's time. A report whose velocity jumps by more than ``max_jump``
    per step since the previous one, or with which no fit explains the history (a
    manoeuvre), restarts that intruder's history at it.

    ``explained`` (after ``forecast``): at least ``min_reports`` reports fitted within
    ``tolerance``, and a forecast for now within ``max_offset`` of the onboard picture (a
    track the plausibility check moved or suppressed is not explained: the caller falls back
    on the picture).
    """

    def __init__(
        self,
        window: int = 8,
        min_reports: int = 4,
        max_frequency: float = 5.0,
        grid_step: float = 0.1,
        tolerance: float = 0.01,
        max_jump: float = 1.0,
        max_offset: float = 0.5,
        refine_steps: int = 20,
    ) -> None:
        if not 4 <= min_reports <= window:
            raise ValueError("ReportTracker needs 4 ≤ min_reports ≤ window")
        self.window, self.min_reports = int(window), int(min_reports)
        self.grid = np.arange(0.0, max_frequency + 1e-9, grid_step)
        self.tolerance, self.max_jump, self.max_offset = tolerance, max_jump, max_offset
        self.refine_steps = int(refine_steps)
        self.reset()

    def reset(self) -> None:
        self.positions: np.ndarray | None = None  # (W, B, N, 3), oldest first
        self.velocities: np.ndarray | None = None
        self.times: np.ndarray | None = None  # (W, B, N) times of validity
        self.count: np.ndarray | None = None  # (B, N) reports in the current history
        self.theta: np.ndarray | None = None  # (B, N, 3, 4) the fit, τ from the last report
        self.omega: np.ndarray | None = None  # (B, N, 3)
        self.fitted: np.ndarray | None = None  # (B, N) the fit explains its reports
        self.explained: np.ndarray | None = None
        self.picture: np.ndarray | None = None
        self.clock = 0.0
        self.dt = 0.1

    def update(self, nav: NavigationData) -> None:
        """Append the step's new reports and refit the intruders that have one."""
        report = nav.reports
        if report is None:
            raise ValueError("ReportTracker needs nav.reports (a scenario with sensors)")
        self.dt = nav.constants.dt
        self.picture = nav.centres
        p2, v2 = report.position, report.velocity
        w = self.window
        if self.positions is None or self.positions.shape[1:] != p2.shape:
            self.clock = 0.0
            self.positions = np.repeat(p2[None], w, axis=0)
            self.velocities = np.repeat(v2[None], w, axis=0)
            self.times = np.repeat(-report.age[None], w, axis=0)
            self.count = report.sent.astype(np.int64)
            self.theta = np.zeros((*p2.shape, 4))
            self.theta[..., 0], self.theta[..., 1] = p2, v2
            self.omega = np.zeros(p2.shape)
            self.fitted = np.zeros(p2.shape[:2], dtype=bool)
            return
        assert self.velocities is not None and self.times is not None
        assert self.count is not None and self.fitted is not None
        assert self.theta is not None and self.omega is not None
        self.clock += self.dt
        valid = self.clock - report.age
        new = report.sent & (valid > self.times[-1] + 1e-9)
        steps = np.maximum((valid - self.times[-1]) / self.dt, 1.0)
        restart = new & (
            (self.count == 0)
            | (np.abs(v2 - self.velocities[-1]).max(axis=2) > self.max_jump * steps)
        )
        shift = new & ~restart
        for buffer, value in ((self.positions, p2), (self.velocities, v2), (self.times, valid)):
            buffer[:-1, shift] = buffer[1:, shift]
            buffer[-1, shift] = value[shift]
            buffer[:, restart] = value[restart]
        self.count = np.where(
            restart, 1, np.where(shift, np.minimum(self.count + 1, w), self.count)
        )
        self.fitted &= ~restart
        refit = new & (self.count >= self.min_reports)
        if refit.any():
            theta, omega, good = self._fit(refit)
            b, n = np.nonzero(refit)
            self.theta[b, n], self.omega[b, n], self.fitted[b, n] = theta, omega, good
            # No fit explains the history with the newest report (a manoeuvre, a new
            # track under the old one's slot): the history restarts at that report.
            lost_b, lost_n = b[~good], n[~good]
            for buffer in (self.positions, self.velocities, self.times):
                buffer[:, lost_b, lost_n] = buffer[-1, lost_b, lost_n]
            self.count[lost_b, lost_n] = 1

    def _fit(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fit of the intruders in the ``(B, N)`` mask ``rows``: θ ``(S, 3, 4)``, ω
        ``(S, 3)`` and whether it explains the reports ``(S,)``."""
        assert self.positions is not None and self.velocities is not None
        assert self.times is not None and self.count is not None
        w = self.window
        tau = (self.times[:, rows] - self.times[-1, rows])[..., None]  # (W, S, 1)
        tau = np.broadcast_to(tau, (*tau.shape[:2], 3))
        used = (np.arange(w)[:, None] >= (w - self.count[rows])[None])[..., None]  # (W, S, 1)
        weight = np.concatenate([used, used]).astype(np.float64)
        y = np.concatenate([self.positions[:, rows], self.velocities[:, rows]]) * weight

        def solve(omega: np.ndarray):
            """The fit at ``(R, S, 3)`` frequencies, all ``R`` in one batch: each (intruder,
            axis) is its own 4 × 4 system, so batching changes no bit of any of them."""
            r = omega.shape[0]
            flat_omega = omega.reshape(r * omega.shape[1], 3)
            x = self._design(flat_omega, np.tile(tau, (1, r, 1)))
            x = x * np.tile(weight, (1, r, 1))[..., None]  # (2W, R·S, 3, 4)
            target = np.tile(y, (1, r, 1))
            flat = (flat_omega < 1e-9)[..., None, None] * np.diag([0.0, 0.0, 1.0, 1.0])
            normal = np.einsum("ksai,ksaj->saij", x, x) + flat + np.eye(4) * 1e-12
            rhs = np.einsum("ksai,ksa->sai", x, target)[..., None]
            theta = np.linalg.solve(normal, rhs)[..., 0]
            residual = np.einsum("ksai,sai->ksa", x, theta) - target
            shape = (r, *omega.shape[1:])
            return (
                theta.reshape(*shape, 4),
                (residual * residual).sum(axis=0).reshape(shape),
                np.abs(residual).max(axis=0).reshape(shape),
            )

        shape = tau.shape[1:]
        grid = np.broadcast_to(self.grid[:, None, None], (self.grid.size, *shape))
        grid_theta, errors, grid_largest = solve(grid)  # (G, S, 3): every grid point at once
        best = errors.argmin(axis=0)
        low = self.grid[np.maximum(best - 1, 0)]
        high = self.grid[np.minimum(best + 1, self.grid.size - 1)]
        golden = (math.sqrt(5.0) - 1.0) / 2.0
        for _ in range(self.refine_steps):  # golden-section search on the squared residual
            a, b = high - golden * (high - low), low + golden * (high - low)
            pair = solve(np.stack([a, b]))[1]
            left = pair[0] < pair[1]
            high, low = np.where(left, b, high), np.where(left, low, a)
        omega = 0.5 * (low + high)
        refined_theta, refined_errors, refined_largest = (v[0] for v in solve(omega[None]))
        straight = errors[0] <= refined_errors  # a straight axis: the grid's ω = 0 fit
        omega = np.where(straight, 0.0, omega)
        theta = np.where(straight[..., None], grid_theta[0], refined_theta)
        largest = np.where(straight, grid_largest[0], refined_largest)
        return theta, omega, largest.max(axis=1) <= self.tolerance

    @staticmethod
    def _design(omega: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Position rows then velocity rows ``(2W, S, 3, 4)``: 1, τ, cos ωτ, sin ωτ."""
        c, s = np.cos(omega * tau), np.sin(omega * tau)
        one, zero = np.ones_like(tau), np.zeros_like(tau)
        position = np.stack([one, tau, c, s], axis=-1)
        velocity = np.stack([zero, one, -omega * s, omega * c], axis=-1)
        return np.concatenate([position, velocity])

    def state_at(self, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's ``(…, B, N, 3)`` positions and velocities ``steps`` (``(…, B, N)``,
        any sign: the past too) look-ahead steps from now; an intruder without a fit is
        flown straight from its latest report."""
        if self.theta is None or self.omega is None or self.times is None:
            raise ValueError("ReportTracker: no report yet (update first)")
        assert self.fitted is not None and self.positions is not None
        assert self.velocities is not None
        tau = (self.clock - self.times[-1] + np.asarray(steps) * self.dt)[..., None]
        t0, t1, t2, t3 = np.moveaxis(self.theta, -1, 0)
        omega = self.omega
        c, s = np.cos(omega * tau), np.sin(omega * tau)
        centres = t0 + t1 * tau + t2 * c + t3 * s
        velocities = t1 - t2 * omega * s + t3 * omega * c
        straight = ~self.fitted[..., None]
        centres = np.where(straight, self.positions[-1] + self.velocities[-1] * tau, centres)
        velocities = np.where(straight, self.velocities[-1], velocities)
        return centres, velocities

    def forecast(self, horizon: int) -> Forecast:
        """The fitted tracks flown on ``horizon`` steps from now (from the latest report's
        time); an intruder without a fit is flown straight from its latest report."""
        if self.theta is None:
            raise ValueError("ReportTracker.forecast before any update")
        assert self.fitted is not None and self.count is not None and self.picture is not None
        look = np.broadcast_to(
            np.arange(horizon + 1)[:, None, None], (horizon + 1, *self.fitted.shape)
        )
        centres, velocities = self.state_at(look)
        agrees = np.abs(centres[0] - self.picture).max(axis=2) <= self.max_offset
        self.explained = self.fitted & (self.count >= self.min_reports) & agrees
        return Forecast(centres, velocities)


class PicturePredictor:
    """The onboard traffic picture the flow field will read over the horizon, predicted.

    Where reports are stale and periodic (``nav.reports``), the flow does not fly on the
    intruders but on the onboard tracker's picture
    (:class:`~skyshield.envs.surveillance.Surveillance`, step 4): each track's last accepted
    report extrapolated at its reported velocity and the acceleration between its last two
    accepted reports (:func:`~skyshield.envs.surveillance.track_acceleration`). It mirrors that
    tracker from the reports it sees, and predicts the reports still to come on the
    broadcast schedule learnt from the stream — the period: the shortest interval between
    two arrivals on one track; the latency: the smallest age of a report on arrival — each
    the intruders' predicted state (a track model's, :meth:`ReportTracker.state_at`) at its
    time of validity. A message is assumed delivered: a lost one leaves the picture coasting
    one period longer than predicted. Before a period has been seen, no new report is
    predicted.

    ``update(nav)`` once per step, then ``forecast(horizon, tracker)``: ``(H + 1, B, N, 3)``
    centres and velocities, step 0 the present picture as the tracker extrapolates it (the
    cross-check of the onboard sensor, which may move a nearby track, is not part of it:
    :func:`predict_clearance` reads the intruders' motion within its range).
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.position: np.ndarray | None = None  # (B, N, 3) the last accepted report
        self.velocity: np.ndarray | None = None
        self.valid: np.ndarray | None = None  # (B, N) its time of validity
        self.accel: np.ndarray | None = None  # (B, N, 3) the tracker's acceleration
        self.arrival: np.ndarray | None = None  # (B, N) the clock when it arrived
        self.period: int | None = None  # steps between broadcasts, once seen
        self.latency: int | None = None  # steps of age on arrival
        self.known: np.ndarray | None = None  # (B, N) tracks that have had a report
        self.clock = 0.0
        self.dt = 0.1

    def update(self, nav: NavigationData) -> None:
        """Mirror the tracker on the step's reports (a new batch shape starts anew)."""
        report = nav.reports
        if report is None:
            raise ValueError("PicturePredictor needs nav.reports (a scenario with sensors)")
        self.dt = dt = nav.constants.dt
        p, v = report.position, report.velocity
        if self.position is None or self.position.shape != p.shape:
            self.reset()
            self.dt = dt
            self.position, self.velocity = p.copy(), v.copy()
            self.valid = -report.age.copy()
            self.accel = np.zeros_like(p)
            # Reports received before take-off are not on the broadcast schedule.
            self.arrival = np.full(p.shape[:2], np.nan)
            self.known = report.sent.copy()
            return
        assert self.velocity is not None and self.valid is not None and self.known is not None
        assert self.accel is not None and self.arrival is not None
        self.clock += dt
        valid = self.clock - report.age
        new = report.sent & (valid > self.valid + 1e-9)
        if not new.any():
            return
        again = new & self.known
        accel = track_acceleration(v - self.velocity, valid - self.valid)
        self.accel[again] = accel[again]
        self.accel[new & ~self.known] = 0.0
        timed = again & np.isfinite(self.arrival)
        if timed.any():
            interval = round(float((self.clock - self.arrival[timed]).min()) / dt)
            if interval >= 1:
                self.period = interval if self.period is None else min(self.period, interval)
        lag = round(float(report.age[new].min()) / dt)
        self.latency = lag if self.latency is None else min(self.latency, lag)
        self.position[new], self.velocity[new] = p[new], v[new]
        self.valid[new], self.arrival[new] = valid[new], self.clock
        self.known |= new

    def forecast(self, horizon: int, tracker: ReportTracker) -> tuple[np.ndarray, np.ndarray]:
        """``(H + 1, B, N, 3)`` the picture's centres and velocities at look-ahead steps
        ``0 … H``, new reports from ``tracker``'s model of the intruders."""
        if self.position is None or self.velocity is None or self.valid is None:
            raise ValueError("PicturePredictor.forecast before any update")
        assert self.accel is not None and self.arrival is not None and self.known is not None
        dt = self.dt
        look = np.arange(horizon + 1)[:, None, None]  # (H + 1, 1, 1) steps
        age = (self.clock - self.valid)[None] + look * dt  # (H + 1, B, N)
        centres, velocities = extrapolate_track(self.position, self.velocity, self.accel, age)
        if self.period is None or self.latency is None:
            return centres, velocities
        period, latency = self.period, self.latency
        # The next broadcasts after now, on each track's own schedule (a message expected
        # and not received was lost: the schedule goes on).
        since = np.rint(np.nan_to_num((self.clock - self.arrival) / dt)).astype(np.int64)
        arrive = period - since % period  # (B, N) look-ahead step of the next arrival
        last_v, last_t = self.velocity, self.valid
        while True:
            live = arrive <= horizon
            if not live.any():
                break
            valid_step = arrive - latency
            p_new, v_new = tracker.state_at(valid_step)
            t_new = self.clock + valid_step * dt
            a_new = track_acceleration(v_new - last_v, t_new - last_t)
            tau = (look - valid_step[None]) * dt  # (H + 1, B, N)
            after = ((look >= arrive[None]) & live[None] & self.known[None])[..., None]
            moved, moving = extrapolate_track(p_new, v_new, a_new, tau)
            centres = np.where(after, moved, centres)
            velocities = np.where(after, moving, velocities)
            last_v, last_t = v_new, t_new
            arrive = arrive + period
        return centres, velocities


class WindEstimator:
    """The wind on the UAV's own motion, estimated from the navigation solution, and its
    forecast over the monitor's horizon.

    After each step, the residual between the believed displacement and the one the flown
    IFDS parameters commanded (the flow of the step's own picture, through the kinematic
    limits: what the simulator's velocity loop flew before the wind) is the wind plus the
    navigation filter's noise; it is averaged with ``gain`` per step. The forecast is the
    mean of a first-order Gauss–Markov gust started there, ``w·exp(−τ/T)`` for an assumed
    correlation time ``T`` (``time``): the UAV is predicted to drift by about ``w·T`` at
    most, however long the horizon.

    Args:
        time: the assumed gust correlation time ``T`` (s, > 0).
        gain: the averaging gain per step, in (0, 1].
        max_speed: a residual faster than this (m/s) is no wind (a new episode, a jump of
            the fix): that UAV's estimate restarts at 0.

    What it trusts is the navigation solution, like the rest of the monitor: a spoofed fix
    that drifts reads as wind (docs/safety.md).
    """

    def __init__(self, time: float = 2.0, gain: float = 0.1, max_speed: float = 1.0) -> None:
        if not (time > 0 and 0 < gain <= 1 and max_speed > 0):
            raise ValueError("WindEstimator needs time > 0, gain in (0, 1] and max_speed > 0")
        self.time, self.gain, self.max_speed = float(time), float(gain), float(max_speed)
        self.estimate: np.ndarray | None = None  # (B, 3) m/s

    def reset(self) -> None:
        self.estimate = None

    def update(self, previous: NavigationData, flown: np.ndarray, nav: NavigationData) -> None:
        """One step's residual: ``previous`` the navigation data the step was flown from,
        ``flown`` ``(B, 3)`` its actions, ``nav`` the data after it."""
        b = nav.position.shape[0]
        if self.estimate is None or self.estimate.shape[0] != b:
            self.estimate = np.zeros((b, 3))
        if previous.position.shape != nav.position.shape or flown.shape != (b, ACT_DIM):
            self.estimate[:] = 0.0
            return
        rho0, sigma0, theta = action_to_params(flown).T
        commanded = ifds_velocity(
            previous.position.T,
            previous.goal[:, None],
            previous.centres.transpose(2, 1, 0),
            previous.velocities.transpose(2, 1, 0),
            previous.axes,
            previous.exponents,
            rho0,
            sigma0,
            theta,
            previous.constants,
        )
        velocity, _ = limit_velocity(commanded, previous.direction.T, previous.constants)
        dt = nav.constants.dt
        residual = (nav.position - previous.position) / dt - velocity.T
        size = np.linalg.norm(residual, axis=1)
        # Below 1e-9 m/s the residual is the float rounding of the recomputed flow (exact
        # navigation without wind): no wind, so that such flights are predicted bit for bit
        # as without the estimate.
        residual[size < 1e-9] = 0.0
        jump = ~(size <= self.max_speed)  # NaN too
        self.estimate += self.gain * (np.where(jump[:, None], 0.0, residual) - self.estimate)
        self.estimate[jump] = 0.0

    def forecast(self, horizon: int, dt: float) -> np.ndarray | None:
        """``(horizon, B, 3)`` the drift at look-ahead steps ``1 … horizon`` (None before
        any update)."""
        if self.estimate is None or not self.estimate.any():
            return None
        decay = np.exp(-np.arange(horizon) * dt / self.time)[:, None, None]
        return decay * self.estimate[None]


def predict_clearance(
    nav: NavigationData,
    actions: np.ndarray,
    horizon: int,
    rows: np.ndarray | None = None,
    forecast: Forecast | None = None,
    growth: float = 0.0,
    backup: np.ndarray | None = None,
    commit: int = 1,
    reference: bool = False,
    drift: np.ndarray | None = None,
    closing: float = 0.0,
    stop_below: np.ndarray | float | None = None,
    reach: ReachableSets | None = None,
) -> np.ndarray:
    """Predicted minimum gap to any protection sphere over ``horizon`` steps.

    Args:
        nav: the navigation data of ``B`` UAVs.
        actions: ``(B', C, 3)`` candidate actions in [−1, 1] per UAV (``B'`` = ``len(rows)``).
        horizon: steps to predict (≥ 1).
        rows: the UAVs of ``nav`` the candidates belong to (default: all ``B``).
        forecast: the intruders' predicted motion over at least ``horizon`` steps, for all
            ``B`` UAVs (default: :func:`extrapolate`, straight lines at the reported velocity),
            with its error bound (``spread``) and how far it is trusted (``steps``).
        growth: metres per second of look-ahead subtracted from each predicted gap: room
            for a forecast error that grows with the horizon.
        backup: ``(3,)`` an action flown after the first ``commit`` steps (Simplex's
            recoverability check: is the candidate safe *and* does the verified backup still
            keep the UAV clear after it?). None: the candidate for the whole horizon.
        reference: roll the NumPy kernel of :mod:`skyshield.envs.ifds` (the reference the
            simulator steps) instead of its compiled twin :mod:`skyshield.envs.ifds_jit`
            (the default: the same arithmetic, 1e-7 apart, one call for the horizon).
        drift: ``(≥ horizon, B, 3)`` a velocity added to each UAV's own motion at each
            look-ahead step (the estimated wind, :class:`WindEstimator`), for all ``B`` UAVs;
            None: none.
        closing: seconds of approach speed subtracted from each predicted gap: room for a
            timing error, which costs separation in proportion to the speed at which the UAV
            and the intruder close (0: none).
        stop_below: ``(B', C)`` (or a scalar): a candidate whose predicted gap falls below it
            stops being rolled (the compiled kernel only): its result is then some gap below
            ``stop_below``, not its minimum — for a caller who only needs to know that it is
            below (a threshold, or a bound no other candidate needs to beat). The others'
            results are exactly as without it.
        reach: the intruders' reachable sets over their first look-ahead steps
            (:func:`~skyshield.safety.reach.reachable_sets`), for all ``B`` UAVs: the gap is
            then also the smallest to them over those steps (see
            :func:`predict_assured_clearance` for the two apart).

    Returns:
        ``(B', C)`` the smallest predicted
        ``|P − O_n| − R_n − spread_n − growth · t − closing · max(0, −d|P − O_n|/dt)`` over
        the horizon and the intruders trusted that far (metres; ``t`` the look-ahead time of
        the step; +inf if none is).
    """
    nominal, assured = predict_assured_clearance(
        nav,
        actions,
        horizon,
        rows,
        forecast,
        growth,
        backup,
        commit,
        reference,
        drift,
        closing,
        stop_below,
        reach,
    )
    return np.minimum(nominal, assured)


def predict_assured_clearance(
    nav: NavigationData,
    actions: np.ndarray,
    horizon: int,
    rows: np.ndarray | None = None,
    forecast: Forecast | None = None,
    growth: float = 0.0,
    backup: np.ndarray | None = None,
    commit: int = 1,
    reference: bool = False,
    drift: np.ndarray | None = None,
    closing: float = 0.0,
    stop_below: np.ndarray | float | None = None,
    reach: ReachableSets | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict_clearance`'s two gaps apart, from one rollout: ``(B', C)`` the
    smallest predicted gap on the nominal ``forecast`` and ``(B', C)`` the smallest gap to
    the ``reach`` sets (+inf without). With ``stop_below``, a candidate stops once either
    is below it."""
    out = _predict(
        nav,
        actions,
        horizon,
        rows,
        forecast,
        growth,
        backup,
        commit,
        reference,
        drift,
        closing,
        stop_below,
        reach,
    )
    return out[0], out[2]


def flow_velocity(
    nav: NavigationData, actions: np.ndarray, rows: np.ndarray, forecast: Forecast
) -> np.ndarray:
    """``(R, 3)`` the velocity the IFDS flow of ``(R, 3)`` actions commands ``rows`` now
    (eqs 1–3 and the kinematic limits, the forecast's intruders of look-ahead 0, no wind):
    the first step of :func:`predict_clearance`'s rollout."""
    rows = np.asarray(rows)
    rho0, sigma0, theta = action_to_params(np.asarray(actions, dtype=np.float64)).T
    commanded = ifds_velocity(
        nav.position[rows].T,
        nav.goal[:, None],
        forecast.centres[0, rows].transpose(2, 1, 0),
        forecast.velocities[0, rows].transpose(2, 1, 0),
        nav.axes,
        nav.exponents,
        rho0,
        sigma0,
        theta,
        nav.constants,
    )
    velocity, _ = limit_velocity(commanded, nav.direction[rows].T, nav.constants)
    return velocity.T


def predict_goal_distance(
    nav: NavigationData,
    actions: np.ndarray,
    steps: int,
    rows: np.ndarray | None = None,
    forecast: Forecast | None = None,
    reference: bool = False,
    drift: np.ndarray | None = None,
) -> np.ndarray:
    """``(B', C)`` the distance to the goal after flying each candidate for ``steps`` steps
    (arguments as for :func:`predict_clearance`): the progress a choice of parameters makes,
    by the same rollout (the shield's performance floor compares it with the planner's)."""
    return _predict(nav, actions, steps, rows, forecast, 0.0, None, 1, reference, drift)[1]


def _predict(
    nav: NavigationData,
    actions: np.ndarray,
    horizon: int,
    rows: np.ndarray | None,
    forecast: Forecast | None,
    growth: float,
    backup: np.ndarray | None,
    commit: int,
    reference: bool,
    drift: np.ndarray | None = None,
    closing: float = 0.0,
    stop_below: np.ndarray | float | None = None,
    reach: ReachableSets | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rollout behind :func:`predict_clearance` and :func:`predict_goal_distance`: the
    nominal gaps, the goal distances and the reachable-set gaps."""
    rows = np.arange(nav.position.shape[0]) if rows is None else np.asarray(rows)
    actions = np.asarray(actions, dtype=np.float64)
    b, c = actions.shape[0], actions.shape[1]
    if actions.shape != (rows.size, c, ACT_DIM) or horizon < 1:
        raise ValueError(f"actions must be ({rows.size}, C, {ACT_DIM}) and horizon ≥ 1")
    forecast = extrapolate(nav, horizon) if forecast is None else forecast
    if forecast.horizon < horizon or forecast.centres.shape[1:] != nav.centres.shape:
        raise ValueError("the forecast must cover the horizon for every UAV of nav")
    if drift is not None and (drift.shape[0] < horizon or drift.shape[1:] != nav.position.shape):
        raise ValueError("the drift must cover the horizon for every UAV of nav")
    reach_arrays = None
    if reach is not None:
        if reach.steps > horizon or reach.centres.shape[3:] != nav.centres.shape[1:]:
            raise ValueError("the reachable sets must be of nav's intruders, within the horizon")
        reach_arrays = (reach.centres[:, :, rows], reach.radius[:, :, rows])
    picture = None
    if forecast.picture_centres is not None and forecast.picture_velocities is not None:
        picture = (
            forecast.picture_centres[: horizon + 1, rows],
            forecast.picture_velocities[: horizon + 1, rows],
        )
    if not reference:
        spread = forecast.spread
        trusted = None
        if forecast.steps is not None:
            trusted = np.minimum(forecast.steps[rows], horizon)
        gaps, ends, assured = clearance_rollout(
            np.repeat(nav.position[rows], c, axis=0),
            np.repeat(nav.direction[rows], c, axis=0),
            np.repeat(np.arange(rows.size), c),
            action_to_params(actions.reshape(b * c, ACT_DIM)),
            nav.goal,
            forecast.centres[: horizon + 1, rows],
            forecast.velocities[: horizon + 1, rows],
            nav.axes,
            nav.exponents,
            nav.radii,
            nav.constants,
            after=None if backup is None else action_to_params(np.reshape(backup, (1, 3)))[0],
            commit=commit,
            spread=None if spread is None else spread[: horizon + 1, rows],
            trusted=trusted,
            growth=growth,
            closing=closing,
            drift=None if drift is None else drift[:horizon, rows],
            picture=picture,
            sensed_range=forecast.sensed_range,
            stop_below=(
                None
                if stop_below is None
                else np.broadcast_to(np.asarray(stop_below, np.float64), (b, c)).reshape(-1)
            ),
            reach=reach_arrays,  # indexed by each column's row, as the forecast is
        )
        return gaps.reshape(b, c), ends.reshape(b, c), assured.reshape(b, c)
    k = b * c
    # Columns are (UAV, candidate) pairs, component-first as the kernel wants them.
    position = np.repeat(nav.position[rows], c, axis=0).T.copy()  # (3, K)
    direction = np.repeat(nav.direction[rows], c, axis=0).T.copy()
    # (H + 1, 3, N, K) intruder positions and velocities per look-ahead step.
    centres = np.repeat(forecast.centres[: horizon + 1, rows], c, axis=1).transpose(0, 3, 2, 1)
    velocities = np.repeat(forecast.velocities[: horizon + 1, rows], c, axis=1)
    velocities = velocities.transpose(0, 3, 2, 1)
    if picture is not None:
        seen_centres = np.repeat(picture[0], c, axis=1).transpose(0, 3, 2, 1)
        seen_velocities = np.repeat(picture[1], c, axis=1).transpose(0, 3, 2, 1)
    # (H + 1, N, K): the forecast's error bound per step, +inf beyond its trusted steps
    # (an intruder not predicted that far sets no constraint there).
    spread = np.zeros((horizon + 1, *nav.centres.shape[1:2], k))
    if forecast.spread is not None:
        spread += np.repeat(forecast.spread[: horizon + 1, rows], c, axis=1).transpose(0, 2, 1)
    if forecast.steps is not None:
        trusted = np.repeat(forecast.steps[rows], c, axis=0).T  # (N, K)
        beyond = np.arange(horizon + 1)[:, None, None] > trusted[None]
        spread = np.where(beyond, -np.inf, spread)
    rho0, sigma0, theta = action_to_params(actions.reshape(k, ACT_DIM)).T
    after = None
    if backup is not None:
        after = action_to_params(np.asarray(backup, dtype=np.float64).reshape(1, ACT_DIM))[0]
    goal = nav.goal[:, None]
    radii = nav.radii[:, None]
    constants = nav.constants
    dt = constants.dt
    lowest = np.full(k, np.inf)
    assured = np.full(k, np.inf)
    for step in range(1, horizon + 1):
        if after is not None and step == commit + 1:
            rho0, sigma0, theta = (np.full(k, v) for v in after)
        flow_centres, flow_velocities = centres[step - 1], velocities[step - 1]
        if picture is not None:  # the onboard picture, as ifds_jit's rollout reads it
            offset = position[:, None, :] - flow_centres
            near = np.einsum("inb,inb->nb", offset, offset) <= forecast.sensed_range**2
            near &= step > 1
            flow_centres = np.where(near[None], flow_centres, seen_centres[step - 1])
            flow_velocities = np.where(near[None], flow_velocities, seen_velocities[step - 1])
        commanded = ifds_velocity(
            position,
            goal,
            flow_centres,
            flow_velocities,
            nav.axes,
            nav.exponents,
            rho0,
            sigma0,
            theta,
            constants,
        )
        velocity, direction = limit_velocity(commanded, direction, constants)
        if drift is not None:  # the wind moves the UAV, not its direction of flight
            velocity = velocity + np.repeat(drift[step - 1, rows], c, axis=0).T
        position = position + velocity * dt
        offset = position[:, None, :] - centres[step]
        distance = np.sqrt(np.einsum("inb,inb->nb", offset, offset))
        gap = distance - radii - spread[step]
        if closing > 0.0:  # the approach speed times the closing allowance
            relative = velocity[:, None, :] - velocities[step]
            approach = -np.einsum("inb,inb->nb", offset, relative) / np.maximum(distance, 1e-12)
            gap = gap - closing * np.maximum(approach, 0.0)
        np.minimum(lowest, gap.min(axis=0) - growth * step * dt, out=lowest)
        if reach_arrays is not None and step <= reach_arrays[0].shape[1] - 1:
            balls = np.repeat(reach_arrays[0][:, step], c, axis=1)  # (2, K, N, 3)
            offset = position.T[None, :, None, :] - balls
            bound = np.sqrt((offset * offset).sum(-1)) - np.repeat(
                reach_arrays[1][:, step], c, axis=1
            )
            np.minimum(assured, (bound.max(axis=0) - nav.radii).min(axis=1), out=assured)
    ends = np.sqrt(np.einsum("ik,ik->k", position - goal, position - goal))
    return lowest.reshape(b, c), ends.reshape(b, c), assured.reshape(b, c)
