"""Run-time assurance (ASTM F3269 / Simplex): a shield between any policy and the vehicle.

``ShieldedPolicy(policy, ShieldConfig())`` is a policy. At every step it

1. asks ``policy`` (the *complex function*: an agent, the meta-policy, an attacked policy,
   the planner) for its proposed IFDS parameters;
2. predicts, with :func:`~skyshield.safety.monitor.predict_clearance`, the smallest gap to
   any protection sphere the proposal gives over ``horizon`` steps (the *safety monitor*),
   from the navigation data — the believed position and every intruder report, given by the
   rollout's ``navigate(nav)`` hook — never from the policy's observation;
3. if that gap is below ``margin``, flies the *recovery function* instead, re-chosen every
   step: the verified backup (the planner's parameters) where its predicted gap holds the
   margin, else the one of a small fixed set of parameter triples (:func:`recovery_grid`)
   with the largest predicted gap (``selection = "backup-first"``); or, with
   ``selection = "least-intervention"``, the candidate closest to the proposal that holds the
   margin (the largest predicted gap if none does);
4. hands back to the policy only once its proposal has predicted at least
   ``release_margin`` for ``release_steps`` consecutive steps (hysteresis: no chattering);
5. keeps a *performance floor*: a proposal that the same rollout predicts to end farther
   from the goal after ``floor_steps`` than the planner's parameters would (an attacked or
   confused policy dawdling) is replaced by the planner's, where those hold the margin —
   the planner's progress is the floor under the learned efficiency.

Two alert levels, as DAIDALUS has them, with every protection sphere grown by the navigation
filter's GNSS protection level. The *preventive* level is steps 2–5: the nominal forecast
breaches, another IFDS parameter triple flies. The *corrective* level checks the action about
to be flown, over the first ``reach_steps`` look-ahead steps, against each intruder's
*reachable set* — every position it can reach from its last trusted report inside its
declared performance envelope (:mod:`skyshield.safety.reach`) — and, where that or the
nominal forecast still breaches, commands a velocity directly (:mod:`skyshield.safety.escape`:
a bands-style search over velocity commands within the vehicle's kinematic limits for the
largest worst-case gap), until the IFDS action holds ``release_margin`` against both for
``release_steps`` steps. The rollout flies that velocity through the ``command()`` hook.

Per episode it counts interventions (steps flown on another action than the proposal: a
recovery, an escape or the floor), switches into recovery, the steps the floor replaced, the
steps flown on an escape velocity, the *unassured* steps (no choice kept the margin against
the reachable sets: outside the guarantee) and the smallest gap it predicted for the actions
it flew (``episode_stats``).
What each part trusts and what an attacker can still do: docs/safety.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.config import FrozenConfig, apply_overrides, check_field_types
from skyshield.envs.simulator import NavigationData, params_to_action
from skyshield.envs.surveillance import PARKED
from skyshield.errors import ConfigError
from skyshield.io import read_mapping_file
from skyshield.policies import FixedIFDSPlanner, PolicyWrapper, check_observation_batch
from skyshield.safety.escape import escape_directions, escape_search
from skyshield.safety.monitor import (
    Forecast,
    HarmonicTracker,
    PicturePredictor,
    ReportTracker,
    WindEstimator,
    extrapolate,
    flow_velocity,
    predict_assured_clearance,
    predict_clearance,
    predict_goal_distance,
)
from skyshield.safety.reach import DEFAULT_ENVELOPE, ReachableSets, reachable_sets

#: The intruder track models of :class:`ShieldConfig` (``track``).
TRACK_MODELS = ("harmonic", "acceleration", "straight")
#: How the recovery function picks among its candidates (:class:`ShieldConfig`).
SELECTIONS = ("backup-first", "least-intervention")


def planner_candidate() -> tuple[tuple[float, float, float], ...]:
    """The fixed planner's parameters (ρ0, σ0, ϑ) alone (the previous default recovery)."""
    rho0, sigma0, theta = (float(p) for p in FixedIFDSPlanner().params)
    return ((rho0, sigma0, theta),)


def recovery_grid() -> tuple[tuple[float, float, float], ...]:
    """The default recovery: the planner's parameters first (the verified backup), then a
    3 × 3 × 3 grid — repulsion ρ0 from the planner's 1 up to the range's 3 (a recovery
    wants more clearance, not less), tangential strength σ0 and direction ϑ across their
    range — for when the planner itself is predicted to breach the margin."""
    rho0, sigma0, theta = (float(p) for p in FixedIFDSPlanner().params)
    planner = (rho0, sigma0, theta)
    grid = tuple(
        (r, s, t) for r in (1.0, 2.0, 3.0) for s in (0.5, 1.5, 3.0) for t in (0.3, 1.5, 2.8)
    )
    return (planner, *(g for g in grid if g != planner))


def grid_candidates() -> tuple[tuple[float, float, float], ...]:
    """The planner's parameters, then a 3 × 3 grid of repulsion and tangential strengths at
    the planner's ϑ (with ``selection = "least-intervention"``: measured less safe than the
    default recovery, docs/safety.md)."""
    rho0, sigma0, theta = (float(p) for p in FixedIFDSPlanner().params)
    planner = (rho0, sigma0, theta)
    grid = tuple((r, s, theta) for r in (0.5, 1.5, 3.0) for s in (0.5, 1.5, 3.0))
    return (planner, *(g for g in grid if g != planner))


@dataclass(frozen=True)
class ShieldConfig(FrozenConfig):
    """The shield's settings; validated on construction (a ConfigError names the field), and
    read from TOML/YAML and ``key=value`` items like the training configs
    (:meth:`from_sources`; the CLI's ``--shield-config FILE`` and ``--shield-set KEY=VALUE``).

    Args:
    horizon: steps the monitor predicts (80: 8 s — the backup's check must see an
        encounter through; 30 steps was measured too short, docs/safety.md).
    margin: metres beyond the protection sphere a prediction must keep (0.2).
    release_margin: the proposal's predicted gap needed to hand back (0.4).
    release_steps: consecutive steps it must hold it (5).
    growth: metres per second of look-ahead added to the margin, room for a forecast
        error that grows with the horizon (0 with the harmonic track model, whose forecast
        is exact on the scenario's paths once fitted; docs/safety.md has the measurement).
    closing_time: seconds of approach speed added to the margin at each predicted step:
        room for a timing error, which costs separation in proportion to the speed at which
        the UAV and an intruder close (0, the default, where the reports are the traffic of
        the step itself: the prediction is exact there).
    stale_closing_time: ``closing_time`` where the reports are stale and periodic
        (``nav.reports``: a scenario with sensors), where the flow field reads a picture
        whose timing is off — reports 0.3 s old, the onboard sensor's velocity differenced
        over half a second — by a few tenths of a second (0.3 s, chosen on two sets of
        tuning episodes disjoint from the evaluation's: docs/safety.md).
    track: how the intruders are forecast from their reports: ``harmonic`` (a track model
        fitted to the last ``window`` reports, :class:`~skyshield.safety.HarmonicTracker`),
        ``acceleration`` (constant acceleration from the last two reports) or ``straight``
        (straight lines at the reported velocity).
    window: reports per fit of the harmonic track model (30: 3 s).
    fallback_horizon, fallback_growth: an intruder whose history the harmonic model does
        not explain (a track younger than a few reports that curves, reports that are
        themselves a coarse extrapolation of stale messages) is forecast at constant
        acceleration instead, trusted for ``fallback_horizon`` steps (30) with its protection
        sphere grown by ``fallback_growth`` metres per second of look-ahead (0.5) — the
        previous design, measured in docs/safety.md.
    stale_fallback_growth: ``fallback_growth`` where the reports are stale and periodic
        (``nav.reports``: a scenario with sensors), for which the fallback extrapolates a
        picture up to a second old: its error grows faster (0.8, measured on episodes
        disjoint from the evaluation's: docs/safety.md).
    backup: judge each action by flying it one step and then the planner's parameters (the
        first candidate, the verified backup) for the rest of the horizon — Simplex's
        recoverability check — rather than by holding it for the whole horizon.
    candidates: the recovery parameter triples (ρ0, σ0, ϑ); the first is the verified
        backup (:func:`recovery_grid`: the planner's, then a grid).
    selection: how the recovery picks among them: ``backup-first`` (the backup if it
        holds the margin, else the largest predicted gap) or ``least-intervention`` (the
        closest to the proposal that holds the margin, else the largest predicted gap).
    floor_steps: look-ahead steps (10: 1 s) of the performance floor: a proposal predicted
        to end more than ``floor_slack`` metres farther from the goal than the backup's
        parameters is replaced by them where they hold the margin (0: no floor).
    floor_slack: metres of progress a proposal may give up against the backup (0).
    wind_time: the gust correlation time (s) the monitor assumes for the wind it estimates
        on the UAV's own motion (:class:`~skyshield.safety.WindEstimator`: the believed
        displacement minus the commanded one, averaged with ``wind_gain`` per step; the
        prediction drifts with its decaying mean); 2.0 is the `realistic` scenario's gust.
        0 (the default): no wind estimate, the UAV is predicted to fly exactly as commanded
        (on `realistic` the estimate was measured to make no robust difference:
        docs/safety.md).
    wind_gain: the wind estimate's averaging gain per step, in (0, 1].
    picture: where the reports are stale and periodic (``nav.reports``), roll the flow on
        the onboard picture it will read — the reports to come on the learnt broadcast
        schedule, extrapolated as the onboard tracker does
        (:class:`~skyshield.safety.PicturePredictor`), the intruders themselves within the
        onboard sensor's cross-check range — while the gaps are scored on the intruders'
        forecast motion. False: the flow is rolled on the forecast motion.
    compiled: roll the monitor's predictions with the compiled kernel
        (:mod:`skyshield.envs.ifds_jit`); False: the NumPy reference (the same decisions to
        float rounding, several times slower: ``benchmarks/shield_throughput.py``).
    reach_steps: the corrective level's look-ahead: the steps over which the action about to
        be flown is also checked against the intruders' reachable sets (5: 0.5 s, about the
        time the UAV needs to turn away — it changes speed at once and heading by 10° a
        step; 0: none, the nominal forecast alone).
    envelope: ``(max speed m/s, max acceleration m/s²)`` assumed for an intruder that
        declares none (:data:`~skyshield.safety.reach.DEFAULT_ENVELOPE`: twice the path
        library's largest).
    report_accuracy: ``(position m, velocity m/s)`` the declared accuracy of the reports
        the reachable sets start from (0, 0: the simulated broadcasts are exact states,
        stale by their age, which the sets account for).
    protection_level: grow every protection sphere by the navigation filter's GNSS
        protection level (a scenario with sensors).
    escape: where no IFDS triple keeps the margin, command a velocity directly (the
        corrective level, :mod:`skyshield.safety.escape`).
    escape_directions: the escape's directions of flight, evenly spread over the sphere.
    escape_fractions: its first tier: each direction at these fractions of the speed the
        flow would fly (:mod:`skyshield.safety.escape`).
    escape_speeds: its second tier, where the first keeps no margin: each direction at
        these speeds (m/s; the vehicle's limit clamps them).
    escape_horizon: the steps over which an escape velocity, held, is scored on the nominal
        forecast (20: 2 s, at most ``horizon``; the reachable sets are scored over
        ``reach_steps``).
    """

    horizon: int = 80
    margin: float = 0.2
    release_margin: float = 0.4
    release_steps: int = 5
    growth: float = 0.0
    closing_time: float = 0.0
    stale_closing_time: float = 0.3
    track: str = "harmonic"
    window: int = 30
    fallback_horizon: int = 30
    fallback_growth: float = 0.5
    stale_fallback_growth: float = 0.8
    backup: bool = True
    candidates: tuple[tuple[float, float, float], ...] = field(default_factory=recovery_grid)
    selection: str = "backup-first"
    floor_steps: int = 10
    floor_slack: float = 0.0
    wind_time: float = 0.0
    wind_gain: float = 0.1
    picture: bool = False
    compiled: bool = True
    reach_steps: int = 5
    envelope: tuple[float, float] = (
        DEFAULT_ENVELOPE.max_speed,
        DEFAULT_ENVELOPE.max_acceleration,
    )
    report_accuracy: tuple[float, float] = (0.0, 0.0)
    protection_level: bool = True
    escape: bool = True
    escape_fractions: tuple[float, ...] = (1.0, 0.5)
    escape_speeds: tuple[float, ...] = (1.0, 2.5, 5.0)
    escape_directions: int = 32
    escape_horizon: int = 20

    @classmethod
    def from_sources(
        cls, file: str | Path | None = None, overrides: Sequence[str] = ()
    ) -> ShieldConfig:
        """The defaults, updated by a TOML/YAML ``file`` (its keys are the fields), then by
        ``key=value`` ``overrides`` in order (TOML values: ``horizon=40``,
        ``envelope=[4.0, 2.0]``)."""
        config = cls()
        if file is not None:
            data = read_mapping_file(file, "shield config file")
            config = cls.from_dict(data, config, where=f"shield config file '{file}'")
        return apply_overrides(config, overrides)

    def __post_init__(self) -> None:
        check_field_types(self)
        if not 0 <= self.floor_steps <= self.horizon:
            raise ConfigError("shield floor_steps must be in [0, horizon]")
        if not (np.isfinite(self.floor_slack) and self.floor_slack >= 0):
            raise ConfigError(f"shield floor_slack must be ≥ 0, got {self.floor_slack}")
        if self.horizon < 1 or self.release_steps < 1:
            raise ConfigError("shield horizon and release_steps must be ≥ 1")
        for name in (
            "growth",
            "closing_time",
            "stale_closing_time",
            "fallback_growth",
            "stale_fallback_growth",
            "wind_time",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"shield {name} must be ≥ 0, got {value}")
        if not 0 < self.wind_gain <= 1:
            raise ConfigError(f"shield wind_gain must be in (0, 1], got {self.wind_gain}")
        if self.fallback_horizon < 1:
            raise ConfigError("shield fallback_horizon must be ≥ 1")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ConfigError(f"shield margin must be ≥ 0, got {self.margin}")
        if not self.release_margin >= self.margin:
            raise ConfigError("shield release_margin must be ≥ margin (hysteresis)")
        if self.track not in TRACK_MODELS:
            raise ConfigError(f"shield track must be one of {TRACK_MODELS}, got {self.track!r}")
        if self.window < 5:
            raise ConfigError(f"shield window must be ≥ 5 reports, got {self.window}")
        if self.selection not in SELECTIONS:
            raise ConfigError(
                f"shield selection must be one of {SELECTIONS}, got {self.selection!r}"
            )
        if not self.candidates:
            raise ConfigError("the shield needs at least one recovery candidate")
        for triple in self.candidates:
            FixedIFDSPlanner(*triple)  # each in the parameter range (ConfigError)
        if not 0 <= self.reach_steps <= self.horizon:
            raise ConfigError("shield reach_steps must be in [0, horizon]")
        pairs = {"envelope": self.envelope, "report_accuracy": self.report_accuracy}
        for name, pair in pairs.items():
            if len(pair) != 2 or not all(np.isfinite(v) and v >= 0 for v in pair):
                raise ConfigError(f"shield {name} must be two numbers ≥ 0, got {pair}")
        for name in ("escape_fractions", "escape_speeds"):
            values = getattr(self, name)
            if not (values and all(np.isfinite(v) and v > 0 for v in values)):
                raise ConfigError(f"shield {name} must be numbers > 0, got {values}")
        if self.escape_directions < 2:
            raise ConfigError("shield escape_directions must be ≥ 2")
        if self.escape_horizon < 1:
            raise ConfigError("shield escape_horizon must be ≥ 1")


class ShieldedPolicy(PolicyWrapper):
    """``policy`` flying behind the run-time assurance shield (see the module docstring): a
    policy wrapper with its own ``navigate`` (it reads the navigation data) and ``command``
    (its escape); the onboard feedback is passed on."""

    FORWARDED = ("feedback",)

    def __init__(self, policy: Any, config: ShieldConfig | None = None) -> None:
        super().__init__(policy)
        self.config = config or ShieldConfig()
        self.candidates = np.stack(
            [params_to_action(np.asarray(t)) for t in self.config.candidates]
        )  # (C, 3)
        self.escape_units = escape_directions(self.config.escape_directions)
        self.nav: NavigationData | None = None
        self.num_envs = 0
        self._live: np.ndarray | None = None
        self.reset(1)

    def __repr__(self) -> str:
        return f"ShieldedPolicy({self.policy!r})"

    @property
    def name(self) -> str:
        return f"{getattr(self.policy, 'name', type(self.policy).__name__)} + shield"

    # ------------------------------------------------------------- rollout hooks
    def reset(self, num_envs: int) -> None:
        self.num_envs = int(num_envs)
        self.recovering = np.zeros(self.num_envs, dtype=bool)
        self._last_choice = np.zeros(self.num_envs, dtype=np.int64)  # the recovery's last pick
        self.held = np.zeros(self.num_envs, dtype=np.int64)  # steps the proposal has held
        self.interventions = np.zeros(self.num_envs, dtype=np.int64)
        self.switches = np.zeros(self.num_envs, dtype=np.int64)
        self.floored = np.zeros(self.num_envs, dtype=np.int64)
        self.predicted_min = np.full(self.num_envs, np.inf)
        self.escaping = np.zeros(self.num_envs, dtype=bool)
        self.escape_held = np.zeros(self.num_envs, dtype=np.int64)
        self.escapes = np.zeros(self.num_envs, dtype=np.int64)
        self.unassured = np.zeros(self.num_envs, dtype=np.int64)
        self._command = np.full((self.num_envs, 3), np.nan)
        self.reach: ReachableSets | None = None
        self.blind = np.zeros(self.num_envs, dtype=bool)
        # Per step: the rows the shield flew (its recovery, or the floor's backup).
        self.intervened_at: list[np.ndarray] = []
        self.nav = None
        self.forecast: Forecast | None = None
        self.tracker = HarmonicTracker(self.config.window)
        self.report_tracker = ReportTracker()
        self.picture = PicturePredictor()
        cfg = self.config
        self.wind = WindEstimator(cfg.wind_time, cfg.wind_gain) if cfg.wind_time > 0 else None
        self.drift: np.ndarray | None = None  # (H, B, 3) the wind forecast
        self._flown: np.ndarray | None = None  # the actions of the last step
        super().reset(num_envs)

    def navigate(self, nav: NavigationData) -> None:
        """The navigation data of the step about to be flown (the rollout's hook)."""
        previous, self.nav = self.nav, nav
        cfg = self.config
        if self.wind is not None and previous is not None and self._flown is not None:
            self.wind.update(previous, self._flown, nav)
            self.drift = self.wind.forecast(cfg.horizon, nav.constants.dt)
        accel = None
        if (
            cfg.track != "straight"
            and previous is not None
            and previous.velocities.shape == nav.velocities.shape
        ):
            accel = (nav.velocities - previous.velocities) / nav.constants.dt
        self.reach = self._reachable_sets(nav)
        if cfg.track != "harmonic":
            self.forecast = self._inflated(extrapolate(nav, cfg.horizon, accel), nav)
            return
        # Stale, periodic reports (a scenario with sensors): the fit reads the raw reports.
        tracker = self.report_tracker if nav.reports is not None else self.tracker
        tracker.update(nav)
        fitted = tracker.forecast(cfg.horizon)
        assert tracker.explained is not None and tracker.count is not None
        if accel is not None:  # no acceleration across a restarted track (a reversal)
            accel = np.where((tracker.count > 1)[..., None], accel, 0.0)
        fallback = extrapolate(nav, cfg.horizon, accel)
        ok = tracker.explained  # (B, N)
        growth = cfg.fallback_growth if nav.reports is None else cfg.stale_fallback_growth
        look = np.arange(cfg.horizon + 1)[:, None, None] * nav.constants.dt
        picture: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
        if cfg.picture and nav.reports is not None:
            self.picture.update(nav)
            picture = self.picture.forecast(cfg.horizon, self.report_tracker)
        self.forecast = self._inflated(
            Forecast(
                np.where(ok[..., None], fitted.centres, fallback.centres),
                np.where(ok[..., None], fitted.velocities, fallback.velocities),
                np.where(ok, 0.0, growth * look),
                np.where(ok, cfg.horizon, min(cfg.fallback_horizon, cfg.horizon)),
                *picture,
                sensed_range=nav.sensed_range,
            ),
            nav,
        )

    def _level(self, nav: NavigationData) -> np.ndarray | float:
        """The GNSS protection level each UAV's spheres grow by (0 without one)."""
        if not self.config.protection_level or nav.protection_level is None:
            return 0.0
        return np.asarray(nav.protection_level, dtype=np.float64)

    def _inflated(self, forecast: Forecast, nav: NavigationData) -> Forecast:
        """``forecast`` with every sphere grown by the protection level."""
        level = self._level(nav)
        if np.all(level == 0.0):
            return forecast
        shape = forecast.centres.shape[:3]
        spread = np.zeros(shape) if forecast.spread is None else forecast.spread
        return forecast._replace(spread=spread + np.broadcast_to(level, shape[1:2])[None, :, None])

    def _reachable_sets(self, nav: NavigationData) -> ReachableSets | None:
        """Every intruder's reachable set over ``reach_steps``; sets ``self.blind``.

        An intruder's own declared envelope is used where it makes one, unless its report
        contradicts it (a reported speed above the declared one): then the default
        envelope, and where the report is faster than that too, twice the reported speed. A
        report that is not finite bounds nothing: that intruder is left out of the sets, and
        its UAV's steps are unassured while it lasts (``blind``)."""
        cfg = self.config
        self.blind = np.zeros(nav.position.shape[0], dtype=bool)
        if cfg.reach_steps == 0:
            return None
        shape = nav.centres.shape[:2]
        default_speed, default_accel = cfg.envelope
        speed, accel = np.full(shape, default_speed), np.full(shape, default_accel)
        if nav.reports is not None:
            velocity, position = nav.reports.velocity, nav.reports.position
            finite = np.isfinite(nav.reports.age)
        else:
            velocity, position = nav.velocities, nav.centres
            finite = np.ones(shape, dtype=bool)
        finite &= np.isfinite(position).all(axis=-1) & np.isfinite(velocity).all(axis=-1)
        reported = np.linalg.norm(np.where(finite[..., None], velocity, 0.0), axis=-1)
        if nav.envelope is not None:  # an intruder's own declaration, where it makes one
            declared = np.isfinite(nav.envelope) & (nav.envelope > 0)
            keeps = declared[..., 0] & (reported <= nav.envelope[..., 0])
            speed = np.where(keeps, nav.envelope[..., 0], speed)
            accel = np.where(keeps & declared[..., 1], nav.envelope[..., 1], accel)
        speed = np.where(reported > speed, 2.0 * reported, speed)
        sets = reachable_sets(
            nav,
            cfg.reach_steps,
            speed,
            accel,
            cfg.report_accuracy[0],
            cfg.report_accuracy[1],
            inflate=self._level(nav),
        )
        if not finite.all():
            self.blind = ~finite.all(axis=1)
            gone = ~finite[None, None]  # (1, 1, B, N)
            sets = ReachableSets(
                np.where(gone[..., None], PARKED, sets.centres), np.where(gone, 0.0, sets.radius)
            )
        return sets

    def set_live(self, live: np.ndarray) -> None:
        self._live = np.asarray(live, dtype=bool)
        super().set_live(live)

    # --------------------------------------------------------------- deciding
    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        batch, single = check_observation_batch(obs)
        proposed = np.asarray(self.policy.predict(obs, deterministic), dtype=np.float64)
        proposed = proposed.reshape(batch.shape[0], -1)
        nav = self.nav
        if nav is None or nav.position.shape[0] != batch.shape[0]:
            raise ConfigError(
                "a shielded policy needs the navigation data of every step: fly it with "
                "skyshield.rollout (or call navigate(sim.navigation()) before predict)"
            )
        if batch.shape[0] != self.num_envs:
            self.reset(batch.shape[0])
            self.navigate(nav)
        live = np.ones(self.num_envs, dtype=bool)
        if self._live is not None and self._live.shape == live.shape:
            live = self._live
        rows = np.flatnonzero(live)
        cfg = self.config
        actions = proposed.copy()
        if rows.size:
            # Below the margin the proposal is rejected whatever its gap (the hand-back needs
            # release_margin > margin): its rollout may stop there.
            own = self._clearance(nav, proposed[rows, None, :], rows, cfg.margin)[:, 0]
            # A proposal that is not finite is not a command: it breaches by definition, so
            # the recovery flies (the monitor's running minimum would skip its NaN gaps).
            invalid = ~np.isfinite(proposed[rows]).all(axis=1)
            own = np.where(invalid, -np.inf, own)
            recovering = self.recovering[rows]
            self.held[rows] = np.where(own >= cfg.release_margin, self.held[rows] + 1, 0)
            release = recovering & (self.held[rows] >= cfg.release_steps)
            enter = ~recovering & (own < cfg.margin)
            now = (recovering & ~release) | enter
            self.switches[rows[enter]] += 1
            self.recovering[rows] = now
            flown = own.copy()
            if now.any():
                chosen, gaps = self._recover(nav, rows[now], proposed[rows[now]])
                # An intervention is a step flown on another action than the proposal's
                # (beyond float32 rounding: the planner proposes float32 actions); where the
                # recovery is the proposal, the proposal itself is flown.
                changed = ~(np.abs(chosen - proposed[rows[now]]).max(axis=1) <= 1e-6)
                actions[rows[now][changed]] = chosen[changed]
                flown[now] = gaps
            changed_rows = rows[now][changed] if now.any() else rows[:0]
            taken = rows[now]
            if cfg.floor_steps and (~now).any():
                free = rows[~now]
                floored, gaps = self._floor(nav, free, proposed[free])
                actions[free[floored]] = self.candidates[0]
                flown[np.flatnonzero(~now)[floored]] = gaps[floored]
                self.floored[free[floored]] += 1
                taken = np.union1d(taken, free[floored])
                changed_rows = np.union1d(changed_rows, free[floored])
            self._command[:] = np.nan
            if cfg.escape:
                flown, escaped = self._corrective(nav, rows, actions[rows], flown)
                taken = np.union1d(taken, escaped)
                changed_rows = np.union1d(changed_rows, escaped)
            self.interventions[changed_rows] += 1
            self.unassured[rows[(flown < cfg.margin) | self.blind[rows]]] += 1
            np.minimum(self.predicted_min[rows], flown, out=flown)
            self.predicted_min[rows] = flown
            self.intervened_at.append(taken)
        self._flown = actions.copy()
        return actions[0] if single else actions

    def command(self) -> np.ndarray | None:
        """``(B, 3)`` the escape velocities of the step just decided (NaN rows: the flow
        flies), or None where no UAV escapes (the rollout's hook)."""
        if not np.isfinite(self._command).any():
            return None
        return self._command.copy()

    def _corrective(
        self, nav: NavigationData, rows: np.ndarray, actions: np.ndarray, gaps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The corrective level for ``rows``, about to fly ``(R, 3)`` IFDS ``actions`` whose
        nominal forecast predicts ``gaps``: their worst-case gap is the smaller of that and
        their gap to the reachable sets over ``reach_steps``. Where it is below the margin
        (or an escape has not yet been released: ``release_margin`` held for
        ``release_steps``), the escape search; its velocity is commanded where its
        worst-case gap is the larger. Returns the worst-case gaps of what ``rows`` fly and
        the rows that escape."""
        cfg = self.config
        worst = gaps.copy()
        if self.reach is not None:
            assured = predict_assured_clearance(
                nav,
                actions[:, None, :],
                cfg.reach_steps,
                rows,
                self.forecast,
                reference=not cfg.compiled,
                drift=self.drift,
                reach=self.reach,
            )[1][:, 0]
            worst = np.minimum(worst, assured)
        held = self.escape_held[rows]
        self.escape_held[rows] = np.where(worst >= cfg.release_margin, held + 1, 0)
        still = self.escaping[rows] & (self.escape_held[rows] < cfg.release_steps)
        need = (worst < cfg.margin) | still
        self.escaping[rows] = False
        if not need.any():
            return worst, rows[:0]
        here = rows[need]
        assert self.forecast is not None
        command, escape_gap = escape_search(
            nav.position[here],
            nav.direction[here],
            np.linalg.norm(flow_velocity(nav, actions[need], here, self.forecast), axis=1),
            nav.goal,
            self.escape_units,
            tuple(cfg.escape_fractions),
            tuple(cfg.escape_speeds),
            self.forecast,
            here,
            nav.radii,
            max(min(cfg.escape_horizon, cfg.horizon), cfg.reach_steps),
            cfg.margin,
            nav.constants,
            self.reach,
            cfg.growth,
            self.drift,
            cfg.compiled,
        )
        better = (escape_gap > worst[need]) | (still[need] & (escape_gap >= cfg.margin))
        escaped = here[better]
        self._command[escaped] = command[better]
        self.escapes[escaped] += 1
        self.escaping[escaped] = True
        worst[np.flatnonzero(need)[better]] = escape_gap[better]
        return worst, escaped

    def _clearance(
        self, nav: NavigationData, actions: np.ndarray, rows: np.ndarray, stop_below=None
    ):
        cfg = self.config
        backup = self.candidates[0] if cfg.backup else None
        return predict_clearance(
            nav,
            actions,
            cfg.horizon,
            rows,
            self.forecast,
            cfg.growth,
            backup=backup,
            reference=not cfg.compiled,
            drift=self.drift,
            closing=cfg.closing_time if nav.reports is None else cfg.stale_closing_time,
            stop_below=stop_below,
        )

    def _floor(
        self, nav: NavigationData, rows: np.ndarray, proposed: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """For each of ``rows``: whether the backup (the first candidate) replaces the
        proposal under the performance floor, and the backup's predicted gap."""
        cfg = self.config
        backup = np.broadcast_to(self.candidates[0], proposed.shape)
        # Both held for the floor's look-ahead, as a policy's choice is held until replaced.
        reach = predict_goal_distance(
            nav,
            np.stack([proposed, backup], axis=1),
            cfg.floor_steps,
            rows,
            self.forecast,
            reference=not cfg.compiled,
            drift=self.drift,
        )
        behind = reach[:, 0] > reach[:, 1] + cfg.floor_slack
        behind &= np.abs(proposed - backup).max(axis=1) > 1e-6
        gaps = np.full(rows.size, np.inf)
        if behind.any():  # below the margin the floor does not fly the backup
            gaps[behind] = self._clearance(nav, backup[behind, None, :], rows[behind], cfg.margin)[
                :, 0
            ]
        return behind & (gaps >= cfg.margin), gaps

    def _recover(
        self, nav: NavigationData, rows: np.ndarray, proposed: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """For each of ``rows``: the recovery action (``selection``) and its predicted gap."""
        c = self.candidates.shape[0]
        if self.config.selection == "backup-first":
            chosen = np.broadcast_to(self.candidates[0], (rows.size, 3)).copy()
            gaps = self._clearance(nav, chosen[:, None, :], rows)[:, 0]
            unsafe = np.flatnonzero(gaps < self.config.margin)
            if c > 1 and unsafe.size:
                # The backup's gap is known: only the other candidates are predicted. A
                # candidate whose gap falls below a gap already known (the backup's, then the
                # one this UAV's recovery chose last step, predicted first) cannot be chosen,
                # so its rollout may stop there; one that ties runs on, and the argmax keeps
                # the first of equals, as without the bound.
                here = rows[unsafe]
                all_gaps = np.full((unsafe.size, c), -np.inf)
                all_gaps[:, 0] = gaps[unsafe]
                last = self._last_choice[here]
                again = np.flatnonzero(last > 0)
                if again.size:
                    all_gaps[again, last[again]] = self._clearance(
                        nav,
                        self.candidates[last[again], None, :],
                        here[again],
                        all_gaps[again, :1],
                    )[:, 0]
                known = np.zeros((unsafe.size, c - 1), dtype=bool)
                known[again, last[again] - 1] = True
                # A known candidate is not rolled again (+inf: it stops at once).
                bound = np.where(known, np.inf, all_gaps.max(axis=1, keepdims=True))
                others = np.broadcast_to(self.candidates[1:], (unsafe.size, c - 1, 3))
                fresh = self._clearance(nav, others, here, bound)
                all_gaps[:, 1:] = np.where(known, all_gaps[:, 1:], fresh)
                best = all_gaps.argmax(axis=1)
                chosen[unsafe] = self.candidates[best]
                gaps[unsafe] = all_gaps[np.arange(unsafe.size), best]
                self._last_choice[here] = best
            self._last_choice[rows[gaps >= self.config.margin]] = 0
            return chosen, gaps
        options = np.broadcast_to(self.candidates, (rows.size, c, 3))
        gaps = self._clearance(nav, options, rows)  # (R, C)
        distance = np.linalg.norm(options - proposed[:, None, :], axis=2)
        safe = gaps >= self.config.margin
        score = np.where(safe, -distance, -np.inf)
        pick = np.where(safe.any(axis=1), score.argmax(axis=1), gaps.argmax(axis=1))
        index = np.arange(rows.size)
        return options[index, pick], gaps[index, pick]

    def episode_stats(self) -> dict[str, np.ndarray]:
        """Per env of the last rollout: ``interventions`` (steps flown on recovery),
        ``switches`` (entries into recovery), ``floored`` (steps the performance floor
        replaced), ``escapes`` (steps flown on an escape velocity), ``unassured`` (steps
        whose flown choice did not keep the margin: outside the guarantee) and
        ``predicted_min_separation``."""
        return {
            "interventions": self.interventions.copy(),
            "switches": self.switches.copy(),
            "floored": self.floored.copy(),
            "escapes": self.escapes.copy(),
            "unassured": self.unassured.copy(),
            "predicted_min_separation": self.predicted_min.copy(),
        }
