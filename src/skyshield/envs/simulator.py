"""The batched deconfliction simulator behind the single and the vector environment.

:class:`DeconflictionSim` holds the state of ``B`` independent episodes as arrays and
advances all of them with one call of the IFDS kernel. The Gymnasium environments are thin
shells over it, so a single env and a vector env run the same arithmetic.

True and believed position (docs/environment.md, "Navigation sensor hook"): the UAV's
*true* position moves, collides and is scored; its *believed* position — the true one passed
through an optional :class:`NavigationSensor` — is what the observation is built from and
where the flow field is evaluated. The simulator knows nothing of attacks: a GNSS-spoofing
attack is just a sensor that adds a bias.

True and reported traffic (the surveillance channel, docs/safety.md): the obstacles move,
and conflicts are scored, on their true paths; the flow field, the observation and the
navigation data read their *reports*, which come through
:class:`~skyshield.envs.surveillance.Surveillance` when the scenario has a sensor model or a
surveillance attack or track check is given (else the reports are the true states, with no
cost). A scenario with a :class:`~skyshield.envs.sensors.SensorModel` (``realistic``) also
adds GNSS noise fused with odometry (with the GNSS integrity monitor) and wind on the true
motion.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, cast, runtime_checkable

import numpy as np

from skyshield.envs import ifds_jit
from skyshield.envs.ifds import (
    IFDSConstants,
    ObstacleGeometry,
    ifds_velocity,
    limit_velocity,
    obstacle_geometry,
)
from skyshield.envs.intruders import PathTraffic, Traffic
from skyshield.envs.scenarios import Scenario
from skyshield.envs.sensors import EnvStreams, NavigationFilter, Wind
from skyshield.envs.surveillance import Messages, Surveillance, SurveillanceAttack, TrackCheck
from skyshield.errors import ConfigError

#: Bounds of each IFDS parameter (ρ0, σ0, ϑ); the policy's action in [−1, 1] maps onto them.
PARAM_LOW = 0.1
PARAM_HIGH = 3.0
#: Observations are clipped to ±OBS_BOUND (metres); the observation space says so.
OBS_BOUND = 1.0e4
OBS_DIM = 9
ACT_DIM = 3


def action_to_params(action: np.ndarray) -> np.ndarray:
    """Map actions in [−1, 1] (clipped first) affinely onto [PARAM_LOW, PARAM_HIGH]."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return PARAM_LOW + 0.5 * (a + 1.0) * (PARAM_HIGH - PARAM_LOW)


def params_to_action(params: np.ndarray) -> np.ndarray:
    """Inverse of :func:`action_to_params` for parameters inside the bounds."""
    p = np.asarray(params, dtype=np.float64)
    return 2.0 * (p - PARAM_LOW) / (PARAM_HIGH - PARAM_LOW) - 1.0


@dataclass(frozen=True)
class RewardParams:
    """Weights and constants of the reward (eqs 5–8, docs/environment.md).

    Attributes:
        collision_weight: λ1, weight of the in-obstacle penalty R1.
        distance_weight: λ2, weight of the goal-distance term R2 (and of its goal bonus).
        threat_weight: λ3, weight of the threat-zone penalty R3.
        threat_margin: r, thickness of the threat zone around the protection sphere.
        threat_offset: C2, constant subtracted in the threat zone.
        goal_bonus: C1, added when the goal is reached.
    """

    collision_weight: float = 1.0
    distance_weight: float = 1.0
    threat_weight: float = 1.0
    threat_margin: float = 0.4
    threat_offset: float = 0.3
    goal_bonus: float = 3.0

    def __post_init__(self) -> None:
        for name in ("collision_weight", "distance_weight", "threat_weight", "threat_margin"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"reward.{name}: must be ≥ 0, got {getattr(self, name)}")


class OnboardFeedback(NamedTuple):
    """What the UAV can tell about its last step from its own navigation data alone: its
    believed position and the obstacles as reported (``DeconflictionSim.onboard_feedback``).

    Attributes:
        progress: ``(B,)`` reduction of the believed distance to the goal over the step, as a
            fraction of one step of the attractive flow (``C · dt``, eq 1): about 1 flying
            straight at the goal at the flow's speed, negative moving away.
        clearance: ``(B,)`` separation margin after the step: the believed gap to the nearest
            protection sphere over the threat-zone thickness ``r``, clipped to [0, 1]
            (0 inside a protection sphere, 1 clear of every threat zone).
    """

    progress: np.ndarray
    clearance: np.ndarray


class NavigationData(NamedTuple):
    """What the UAV's navigation holds before a step (``DeconflictionSim.navigation``): its
    believed position and direction of flight, the goal, the intruders as reported, and the
    scenario's obstacle shapes and protection radii (known onboard). A run-time monitor reads
    this, not the policy's 9-float observation.

    Attributes:
        position: ``(B, 3)`` believed positions.
        direction: ``(B, 3)`` unit directions of flight (the kinematic limits start there).
        goal: ``(3,)`` the goal.
        centres, velocities: ``(B, N, 3)`` intruder positions and velocities as reported.
        axes, exponents: ``(3, N, 1)`` obstacle shapes (eq A1), as the kernel wants them.
        radii: ``(N,)`` protection radii.
        constants: the IFDS and kinematic constants.
        reports: where the scenario has a sensor model (stale, periodic reports), each
            track's last accepted report: its ``(B, N, 3)`` position and velocity, its
            ``age`` (seconds since its time of validity) and ``sent`` (the slots that have
            had one); None where the reports are the traffic of the step itself.
        sensed_range: the onboard sensor's range (m) where its cross-check places the
            tracks on what it detects (a scenario with sensors and a track check); 0: none.
        protection_level: ``(B,)`` the navigation filter's bound on the believed
            position's error (m, a scenario with sensors); None: no bound (the believed
            position is all the UAV has).
        envelope: ``(B, N, 2)`` each intruder's declared maximum speed (m/s) and
            acceleration (m/s²), NaN where it declares none; None: none declares any.
    """

    position: np.ndarray
    direction: np.ndarray
    goal: np.ndarray
    centres: np.ndarray
    velocities: np.ndarray
    axes: np.ndarray
    exponents: np.ndarray
    radii: np.ndarray
    constants: IFDSConstants
    reports: Messages | None = None
    sensed_range: float = 0.0
    protection_level: np.ndarray | None = None
    envelope: np.ndarray | None = None


@runtime_checkable
class NavigationSensor(Protocol):
    """Turns true positions into believed ones (the hook GNSS spoofing uses).

    ``reset`` is called with a boolean mask of the episodes that start anew, before the first
    ``measure`` of those episodes; ``measure`` is called once per state, with ``(B, 3)`` true
    positions, and returns ``(B, 3)`` believed positions. A sensor (an attacker) that sets
    ``observes_traffic = True`` is also given the ``(B, N, 3)`` true obstacle centres:
    ``measure(true_position, obstacle_centres)`` (a spoofer that watches the traffic).
    """

    def reset(self, mask: np.ndarray) -> None: ...

    def measure(self, true_position: np.ndarray) -> np.ndarray: ...


class _TrafficSensor(Protocol):
    """A :class:`NavigationSensor` with ``observes_traffic = True``."""

    def measure(self, true_position: np.ndarray, obstacle_centres: np.ndarray) -> np.ndarray: ...


class DeconflictionSim:
    """``B`` deconfliction episodes advanced together (see module docstring).

    State is stored component-first (``(3, B)`` positions, ``(3, N, B)`` obstacles), as the
    kernel in :mod:`skyshield.envs.ifds` wants it; the properties ``position``,
    ``believed_position``, ``obstacle_centres`` and ``obstacle_velocities`` give the usual
    ``(B, 3)`` / ``(B, N, 3)`` views.

    Args:
        scenario: the world.
        num_envs: the batch size ``B``.
        constants: IFDS and kinematic constants.
        reward: reward weights.
        sensor: optional navigation sensor; ``None`` means believed = true (with the
            scenario's sensor model: the GNSS signal, before the receiver's noise).
        surveillance_attack: optional attacker on the intruder reports.
        track_check: optional plausibility check on the intruder reports.
        traffic: how the intruders move (:class:`~skyshield.envs.intruders.Traffic`); None:
            the scenario's encounter model if it has one, else its path library
            (:class:`~skyshield.envs.intruders.PathTraffic`).
            Its ``num_intruders`` must be the scenario's number of obstacles (their shapes
            and protection radii).
    """

    def __init__(
        self,
        scenario: Scenario,
        num_envs: int,
        constants: IFDSConstants | None = None,
        reward: RewardParams | None = None,
        sensor: NavigationSensor | None = None,
        surveillance_attack: SurveillanceAttack | None = None,
        track_check: TrackCheck | None = None,
        traffic: Traffic | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be ≥ 1, got {num_envs}")
        self.scenario = scenario
        self.num_envs = num_envs
        self.constants = constants or IFDSConstants()
        self.reward_params = reward or RewardParams()
        self.sensor = sensor
        b, n = num_envs, scenario.num_obstacles
        self._axes = scenario.axes.T[:, :, None]  # (3, N, 1)
        self._exponents = scenario.exponents.T[:, :, None]
        self._radii = scenario.protection_radii[:, None]  # (N, 1)
        self._goal = np.asarray(scenario.goal, dtype=np.float64)[:, None]  # (3, 1)
        self._goal_scale = max(scenario.nominal_goal_distance, 1e-6)
        rp = self.reward_params
        self._reward_weights = np.array(
            [
                rp.collision_weight,
                rp.distance_weight,
                rp.threat_weight,
                rp.threat_margin,
                rp.threat_offset,
                rp.goal_bonus,
            ]
        )

        self._pos = np.zeros((3, b))
        self._dir = np.zeros((3, b))
        self._believed = np.zeros((3, b))
        self.clock: np.ndarray = np.zeros(b)
        self.steps = np.zeros(b, dtype=np.int64)
        self.path_set = np.zeros(b, dtype=np.int64)
        if traffic is None and scenario.encounters is not None:
            traffic = scenario.encounters.traffic(slots=n)
        self.traffic: Traffic = traffic if traffic is not None else PathTraffic(scenario.path_array)
        if self.traffic.num_intruders != n:
            raise ConfigError(
                f"traffic moves {self.traffic.num_intruders} intruders, the scenario "
                f"'{scenario.name}' has {n} obstacles"
            )
        self.traffic.bind(b, self.constants.dt)
        self._centres = self.traffic.centres
        self._velocities = self.traffic.velocities
        self._end_step = np.full(b, scenario.max_steps, dtype=np.int64)
        self._uniform_radius = bool(np.all(self._radii == self._radii[0]))
        self._perfect = sensor is None and scenario.sensors is None  # and no surveillance
        self._cols = np.arange(b)
        self._geometry: ObstacleGeometry | None = None
        # Episode metrics.
        self.conflicts = np.zeros(b, dtype=np.int64)
        self.steps_in_conflict = np.zeros(b, dtype=np.int64)
        self.min_separation = np.zeros(b)
        self.path_length = np.zeros(b)
        self.total_reward = np.zeros(b)
        self.reached_goal = np.zeros(b, dtype=bool)
        self._inside = np.zeros((n, b), dtype=bool)
        self._believed_goal_distance = np.zeros(b)
        self._progress = np.zeros(b)
        # Realistic sensors and the surveillance channel (None: perfect, the paper's).
        model = scenario.sensors
        dt = self.constants.dt
        self._filter = NavigationFilter(model, b, dt) if model is not None else None
        self._wind = Wind(model, b, dt) if model is not None else None
        self._surveillance: Surveillance | None = None
        if model is not None or surveillance_attack is not None or track_check is not None:
            self._surveillance = Surveillance(model, b, n, dt, surveillance_attack, track_check)
        self._noise = EnvStreams(b, 0)  # each env's reseeded at its reset
        self._detection_noise = EnvStreams(b, 1)
        self._perfect &= self._surveillance is None
        self._set_reports(self._centres, self._velocities)
        slots = self._surveillance.slots if self._surveillance is not None else n
        ghosts = slots - n  # phantom tracks take the first obstacle's shape
        self._rep_axes = np.concatenate([self._axes, np.repeat(self._axes[:, :1], ghosts, 1)], 1)
        self._rep_exponents = np.concatenate(
            [self._exponents, np.repeat(self._exponents[:, :1], ghosts, 1)], 1
        )
        self._rep_radii = np.concatenate([self._radii, np.repeat(self._radii[:1], ghosts, 0)])
        if ghosts:  # the phantoms' protection radius, which their standoff is measured from
            cast(Any, surveillance_attack).radius = float(self._radii[0, 0])
        self._shapes = ifds_jit.shapes(self._rep_axes, self._rep_exponents)

    @classmethod
    def from_options(
        cls,
        scenario: str | Scenario,
        num_envs: int,
        physics: IFDSConstants | dict | None = None,
        reward: RewardParams | dict | None = None,
        sensor: NavigationSensor | None = None,
        surveillance_attack: SurveillanceAttack | None = None,
        track_check: TrackCheck | None = None,
        traffic: Traffic | None = None,
    ) -> DeconflictionSim:
        """Build from a scenario name/file and option dicts, validating each (ConfigError)."""
        from skyshield.envs.options import coerce_options
        from skyshield.envs.scenarios import get_scenario

        return cls(
            get_scenario(scenario),
            num_envs,
            coerce_options(IFDSConstants, physics, "physics"),
            coerce_options(RewardParams, reward, "reward"),
            sensor,
            surveillance_attack,
            track_check,
            traffic,
        )

    # ---------------------------------------------------------------- views
    @property
    def position(self) -> np.ndarray:
        """``(B, 3)`` true positions."""
        return self._pos.T.copy()

    @property
    def believed_position(self) -> np.ndarray:
        """``(B, 3)`` believed positions (what the observation is built from)."""
        return self._believed.T.copy()

    @property
    def realistic(self) -> bool:
        """Whether the scenario has a sensor model (noise, odometry, wind, report delays)."""
        return self._filter is not None

    @property
    def reported_centres(self) -> np.ndarray:
        """``(B, M, 3)`` the obstacle centres as reported (``M`` ≥ ``N`` with ghosts)."""
        return self._rep_centres.transpose(2, 1, 0).copy()

    @property
    def obstacle_centres(self) -> np.ndarray:
        """``(B, N, 3)`` true obstacle centres at the current clock."""
        return self._centres.transpose(2, 1, 0).copy()

    @property
    def obstacle_velocities(self) -> np.ndarray:
        """``(B, N, 3)`` obstacle velocities at the current clock."""
        return self._velocities.transpose(2, 1, 0).copy()

    # ------------------------------------------------------------------ reset
    def reset(
        self,
        mask: np.ndarray,
        rngs: Sequence[np.random.Generator],
        path_set: int | np.ndarray | None = None,
        start: np.ndarray | None = None,
    ) -> None:
        """Start new episodes where ``mask`` is true, drawing from each env's own generator.

        Per env ``i`` the draws are, in order: the traffic's (the path library's: the path-set
        index ``rngs[i].integers(S)``) and the start offset ``rngs[i].uniform(−1, 1, 3)``;
        ``path_set`` (scalar or ``(B,)``, the path library only) and ``start`` (``(3,)`` or
        ``(B, 3)``) override the drawn values after the draws, so the streams stay aligned.
        """
        idx = np.flatnonzero(mask)
        if idx.size == 0:
            return
        sc = self.scenario
        if isinstance(self.traffic, PathTraffic):
            self.traffic.reset(idx, rngs, path_set)
        elif path_set is not None:
            raise ValueError("path_set applies to the scenario's path library only")
        else:
            self.traffic.reset(idx, rngs)
        offsets = np.empty((idx.size, 3))
        for k, i in enumerate(idx):  # reset only: one generator per env, a few draws each
            offsets[k] = rngs[int(i)].uniform(-1.0, 1.0, 3)
        begin = np.asarray(sc.start) + sc.start_noise * offsets
        if start is not None:
            begin = np.broadcast_to(np.asarray(start, dtype=np.float64), (self.num_envs, 3))[idx]
            if not np.isfinite(begin).all():
                raise ValueError("start must be finite")
        self._pos[:, idx] = begin.T
        heading = self._goal - self._pos[:, idx]
        norm = np.sqrt((heading * heading).sum(axis=0))
        self._dir[:, idx] = np.where(
            norm > 1e-12, heading / np.maximum(norm, 1e-12), np.array([[1.0], [0.0], [0.0]])
        )
        self.clock[idx] = 0.0
        self.steps[idx] = 0
        self.path_set[idx] = self.traffic.draw[idx]
        self._centres, self._velocities = self.traffic.centres, self.traffic.velocities
        end = self.traffic.end_step
        self._end_step[idx] = sc.max_steps if end is None else np.minimum(end[idx], sc.max_steps)
        self.conflicts[idx] = 0
        self.steps_in_conflict[idx] = 0
        self.path_length[idx] = 0.0
        self.total_reward[idx] = 0.0
        self.reached_goal[idx] = False
        self._inside[:, idx] = False
        self._progress[idx] = 0.0
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[idx] = True
        if self._filter is not None or self._surveillance is not None:
            # Each reset episode's sensor streams, seeded by a draw from its own generator
            # (after its path set and start: those stay aligned). The onboard sensor has a
            # stream of its own, so that a track check (which alone reads it) leaves the
            # world's draws as they are: paired comparisons.
            for i in idx:
                key = int(rngs[int(i)].integers(2**63))
                world, onboard = np.random.SeedSequence(key).spawn(2)
                self._noise.reseed(int(i), world)
                self._detection_noise.reseed(int(i), onboard)
        if self._wind is not None:
            self._wind.reset(mask, self._noise)
        if self._surveillance is not None:
            self._surveillance.reset(
                mask, self.obstacle_centres, self.obstacle_velocities, self._noise
            )
        if self.sensor is not None:
            self.sensor.reset(mask)
        self._sense(None if idx.size == self.num_envs else idx, reset=mask)
        self.min_separation[idx] = self._clearance()[1][:, idx].min(axis=0)

    # ------------------------------------------------------------------- step
    def step(
        self, action: np.ndarray, command: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance every episode by one step of eqs 2–3.

        Args:
            action: ``(B, 3)`` actions in [−1, 1] (out-of-range values are clipped; NaN raises).
            command: ``(B, 3)`` velocities commanded directly instead of the flow's, or None;
                a row of NaN leaves that episode to the flow. A commanded velocity goes
                through the same speed clamp and kinematic limits as the flow's (a run-time
                assurance escape, :mod:`skyshield.safety.escape`).

        Returns:
            ``reward``, ``terminated`` (goal reached) and ``truncated`` (step limit), each
            of shape ``(B,)``.
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.num_envs, ACT_DIM):
            raise ValueError(
                f"action must have shape ({self.num_envs}, {ACT_DIM}), got {action.shape}"
            )
        if np.isnan(action).any():
            raise ValueError("action contains NaN; expected values in [-1, 1]")
        params = action_to_params(action)
        c = self.constants
        previous_direction = self._dir
        world = (
            self._believed,
            self._goal,
            self._rep_centres,
            self._rep_velocities,
            self._rep_axes,
            self._rep_exponents,
        )
        if ifds_jit.enabled():
            velocity, self._dir = ifds_jit.flow_velocity(
                *world, params, self._dir, c, geometry=self._geometry
            )
        else:
            rho0, sigma0, theta = params.T
            commanded = ifds_velocity(*world, rho0, sigma0, theta, c, geometry=self._geometry)
            velocity, self._dir = limit_velocity(commanded, self._dir, c)
        if command is not None:
            velocity = self._commanded(command, previous_direction, velocity)
        if self._wind is not None:
            velocity = velocity + self._wind.step(self._noise)
        self._pos = self._pos + velocity * c.dt
        self.path_length += np.sqrt((velocity * velocity).sum(axis=0)) * c.dt
        self.steps += 1
        self.clock = self.steps * c.dt
        self._centres, self._velocities = self.traffic.advance(self.clock)

        before = self._believed_goal_distance
        self._sense()
        self._progress = (before - self._believed_goal_distance) / (c.attraction * c.dt)
        reward = self._reward_and_conflicts()
        self.total_reward += reward
        terminated = self.reached_goal.copy()
        truncated = (self.steps >= self._end_step) & ~terminated
        return reward, terminated, truncated

    def _commanded(
        self, command: np.ndarray, previous_direction: np.ndarray, velocity: np.ndarray
    ) -> np.ndarray:
        """The flow's ``velocity`` with the rows of ``command`` that are set replacing it
        (through the kinematic limits); updates the direction of flight of those rows."""
        command = np.asarray(command, dtype=np.float64)
        if command.shape != (self.num_envs, 3):
            raise ValueError(f"command must have shape ({self.num_envs}, 3), got {command.shape}")
        given = np.isfinite(command).all(axis=1)
        if not (given | np.isnan(command).all(axis=1)).all():
            raise ValueError("a command row must be finite or all NaN (no command)")
        if not given.any():
            return velocity
        rows = np.flatnonzero(given)
        flown, direction = limit_velocity(
            command[rows].T, previous_direction[:, rows], self.constants
        )
        velocity = velocity.copy()
        velocity[:, rows] = flown
        self._dir = self._dir.copy()
        self._dir[:, rows] = direction
        return velocity

    def _set_reports(self, centres: np.ndarray, velocities: np.ndarray) -> None:
        self._rep_centres, self._rep_velocities = centres, velocities

    def _sense(self, idx: np.ndarray | None = None, reset: np.ndarray | None = None) -> None:
        """Believed position, the reports, and the obstacle geometry there (reused by the
        next step).

        With ``idx`` (episodes that were just reset) only those columns of the geometry are
        recomputed; ``reset`` is the mask of the episodes that start (the navigation filter
        takes their first fix, the reports their picture before take-off).
        """
        self._believed = self._measure(reset)
        if self._surveillance is None:
            self._set_reports(self._centres, self._velocities)
        else:
            tracks = self._surveillance.report(
                self.clock,
                self.position,
                self.believed_position,
                self.obstacle_centres,
                self.obstacle_velocities,
                self._noise,
                self._detection_noise,
                reset=reset,
            )
            centres = np.ascontiguousarray(tracks.position.transpose(2, 1, 0))
            velocities = np.ascontiguousarray(tracks.velocity.transpose(2, 1, 0))
            if idx is not None:  # the episodes still flying keep their last step's picture
                flying = np.setdiff1d(np.arange(self.num_envs), idx)
                centres[..., flying] = self._rep_centres[..., flying]
                velocities[..., flying] = self._rep_velocities[..., flying]
            self._set_reports(centres, velocities)
        to_goal = self._believed - self._goal
        self._believed_goal_distance = np.sqrt(np.einsum("ib,ib->b", to_goal, to_goal))
        geometry: Callable[..., ObstacleGeometry] = obstacle_geometry
        if ifds_jit.enabled():
            geometry = functools.partial(ifds_jit.obstacle_geometry, kernel_shapes=self._shapes)
        if idx is None or self._geometry is None:
            self._geometry = geometry(
                self._believed, self._rep_centres, self._rep_axes, self._rep_exponents
            )
            return
        part = geometry(
            self._believed[:, idx],
            self._rep_centres[:, :, idx],
            self._rep_axes,
            self._rep_exponents,
        )
        for whole, fresh in zip(self._geometry, part, strict=True):
            whole[..., idx] = fresh

    def _measure(self, reset: np.ndarray | None) -> np.ndarray:
        """``(3, B)`` believed positions: the sensor's (GNSS spoofing) or the true ones, then
        with a sensor model the receiver's noise and the navigation filter."""
        if self.sensor is None:
            fix = self._pos
        else:
            if getattr(self.sensor, "observes_traffic", False):
                traffic_sensor = cast(_TrafficSensor, self.sensor)
                measured = traffic_sensor.measure(self.position, self.obstacle_centres)
            else:
                measured = self.sensor.measure(self.position)
            believed = np.asarray(measured, dtype=np.float64)
            if believed.shape != (self.num_envs, 3) or not np.isfinite(believed).all():
                raise ValueError("navigation sensor returned non-finite or mis-shaped positions")
            fix = np.ascontiguousarray(believed.T)
        if self._filter is None:
            return fix
        model = self._filter.model
        if reset is not None:  # the reset episodes' first fix; the others keep their estimate
            rows = np.flatnonzero(reset)
            fix = fix.copy()
            fix[:, rows] += model.gnss_sigma * self._noise.standard_normal((3,), rows).T
            self._filter.reset(reset, self._pos, fix)
            return self._filter.estimate.copy()
        fix = fix + model.gnss_sigma * self._noise.standard_normal((3,)).T
        return self._filter.update(self._pos, fix, self._noise).copy()

    def cost(self, margin: float = 0.0) -> np.ndarray:
        """``(B,)`` the safety cost of the last step, Safety-Gymnasium's convention: 1.0
        where the true position is inside a protection sphere, or within ``margin`` metres
        of one (``d − R ≤ margin``), else 0.0. The reward does not depend on it."""
        return (self._clearance()[1].min(axis=0) <= margin).astype(np.float64)

    def _clearance(self) -> tuple[np.ndarray, np.ndarray]:
        """``(N, B)`` distances from the true position to each centre, and those minus R."""
        if self._perfect and self._geometry is not None:  # believed = true, reports = truth
            centre_distance = self._geometry.centre_distance
        else:
            offset = self._pos[:, None, :] - self._centres
            centre_distance = np.sqrt(np.einsum("inb,inb->nb", offset, offset))
        return centre_distance, centre_distance - self._radii

    def _reward_and_conflicts(self) -> np.ndarray:
        """Reward of eqs 5–8 at the true position after the move; updates the conflict metrics.

        ``d`` is the distance to the centre of the obstacle whose protection sphere is nearest
        (smallest ``d − R``), ``R`` its protection radius. Inside (``d ≤ R``) the reward is
        ``λ1 ((d − R)/R − 1)`` only; otherwise ``−λ2 |P − P_g| / |P_start − P_g|``, plus
        ``λ3 ((d − (R + r))/(R + r) − C2)`` in the threat zone ``R < d < R + r``, plus
        ``λ2 C1`` on reaching the goal.
        """
        if ifds_jit.enabled():
            return ifds_jit.reward_and_conflicts(
                self._clearance()[0],
                self._radii[:, 0],
                self._pos,
                self._goal[:, 0],
                self._goal_scale,
                self.scenario.goal_tolerance,
                self._reward_weights,
                self._inside,
                self.conflicts,
                self.steps_in_conflict,
                self.min_separation,
                self.reached_goal,
            )
        rp = self.reward_params
        _, clearance = self._clearance()
        gap = clearance.min(axis=0)  # d − R of the nearest protection sphere
        if self._uniform_radius:
            radius = self._radii[0, 0]
        else:
            radius = self._radii[np.argmin(clearance, axis=0), 0]
        to_goal = self._pos - self._goal
        goal_distance = np.sqrt(np.einsum("ib,ib->b", to_goal, to_goal))
        reached = goal_distance <= self.scenario.goal_tolerance
        collided = gap <= 0.0
        in_threat = ~collided & (gap < rp.threat_margin)
        r_collision = gap / radius - 1.0
        r_distance = rp.goal_bonus * reached - goal_distance / self._goal_scale
        r_threat = in_threat * (
            (gap - rp.threat_margin) / (radius + rp.threat_margin) - rp.threat_offset
        )
        reward = np.where(
            collided,
            rp.collision_weight * r_collision,
            rp.distance_weight * r_distance + rp.threat_weight * r_threat,
        )
        inside = clearance <= 0.0
        self.conflicts += (inside & ~self._inside).sum(axis=0)
        self.steps_in_conflict += inside.any(axis=0)
        np.minimum(self.min_separation, gap, out=self.min_separation)
        self.reached_goal |= reached
        self._inside = inside
        return reward

    def navigation(self) -> NavigationData:
        """The navigation data the next step's flow is computed from (see
        :class:`NavigationData`); copies, safe to keep."""
        reports, sensed_range = None, 0.0
        surveillance = self._surveillance
        if surveillance is not None and surveillance.model is not None:
            reports = surveillance.last_reports(self.clock)
            if surveillance.check is not None:
                sensed_range = surveillance.detection_range
        return NavigationData(
            self.believed_position,
            self._dir.T.copy(),
            self._goal[:, 0].copy(),
            self._rep_centres.transpose(2, 1, 0).copy(),
            self._rep_velocities.transpose(2, 1, 0).copy(),
            self._rep_axes,
            self._rep_exponents,
            self._rep_radii[:, 0].copy(),
            self.constants,
            reports,
            sensed_range,
            None if self._filter is None else self._filter.protection_level(),
            self._declared_envelope(),
        )

    def _declared_envelope(self) -> np.ndarray | None:
        """``(B, M, 2)`` the traffic's declared envelopes (NaN for the ghosts' slots)."""
        declared = getattr(self.traffic, "declared_envelope", None)
        if declared is None:
            return None
        m = self._rep_radii.shape[0]
        out = np.full((self.num_envs, m, 2), np.nan)
        out[:, : declared.shape[1]] = declared
        return out

    def onboard_feedback(self) -> OnboardFeedback:
        """The last step as the UAV's own navigation data tell it (never the true world):
        see :class:`OnboardFeedback`. Before any step ``progress`` is 0."""
        assert self._geometry is not None, "reset() before onboard_feedback()"
        gap = (self._geometry.centre_distance - self._rep_radii).min(axis=0)
        margin = max(self.reward_params.threat_margin, 1e-9)
        return OnboardFeedback(self._progress.copy(), np.clip(gap / margin, 0.0, 1.0))

    # ------------------------------------------------------------ observation
    def observe(self) -> np.ndarray:
        """Observation of eq 4 from the believed position: ``(B, 9)`` float32.

        ``[P_goal − P, P_obs − P, v_obs]`` for the obstacle nearest to the believed position
        by surface distance, clipped to ±OBS_BOUND.
        """
        assert self._geometry is not None, "reset() before observe()"
        if ifds_jit.enabled():
            return ifds_jit.observation(
                self._goal[:, 0],
                self._believed,
                self._rep_centres,
                self._rep_velocities,
                self._geometry.surface_distance,
                OBS_BOUND,
            )
        flat = np.argmin(self._geometry.surface_distance, axis=0) * self.num_envs + self._cols
        obs = np.empty((OBS_DIM, self.num_envs))
        obs[0:3] = self._goal - self._believed
        obs[3:6] = self._rep_centres.reshape(3, -1)[:, flat] - self._believed
        obs[6:9] = self._rep_velocities.reshape(3, -1)[:, flat]
        np.clip(obs, -OBS_BOUND, OBS_BOUND, out=obs)
        return obs.T.astype(np.float32)

    def metrics(self) -> dict[str, np.ndarray]:
        """The episode-to-date conflict metrics, one array of shape ``(B,)`` per key.

        ``conflicts``: entries into any obstacle's protection sphere; ``steps_in_conflict``:
        steps ending inside one; ``min_separation``: smallest ``d − R`` seen from the start
        on (negative inside); ``reached_goal``; ``path_length`` (true metres flown);
        ``steps``; ``total_reward``; ``integrity_alarm``: the step at which the GNSS
        integrity monitor alarmed (−1: none, or no sensor model); ``goal_distance``: the
        true distance to the goal now.
        """
        alarm = (
            self._filter.alarm_step.copy()
            if self._filter is not None
            else np.full(self.num_envs, -1, dtype=np.int64)
        )
        return {
            "integrity_alarm": alarm,
            "conflicts": self.conflicts.copy(),
            "steps_in_conflict": self.steps_in_conflict.copy(),
            "min_separation": self.min_separation.copy(),
            "reached_goal": self.reached_goal.copy(),
            "path_length": self.path_length.copy(),
            "steps": self.steps.copy(),
            "total_reward": self.total_reward.copy(),
            "goal_distance": np.sqrt(((self._pos - self._goal) ** 2).sum(axis=0)),
        }
