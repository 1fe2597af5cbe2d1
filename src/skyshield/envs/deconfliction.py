"""``skyshield/Deconfliction-v0``: one UAV, IFDS guidance, moving 3D obstacles."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from skyshield.envs.ifds import IFDSConstants
from skyshield.envs.intruders import Traffic
from skyshield.envs.render import Trajectory, figure_to_rgb, plot_trajectory
from skyshield.envs.scenarios import Scenario
from skyshield.envs.simulator import (
    ACT_DIM,
    OBS_BOUND,
    OBS_DIM,
    DeconflictionSim,
    NavigationSensor,
    RewardParams,
)
from skyshield.envs.surveillance import SurveillanceAttack, TrackCheck
from skyshield.errors import ConfigError

RESET_OPTIONS = {"path_set", "start"}


def observation_space() -> spaces.Box:
    return spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(OBS_DIM,), dtype=np.float32)


def action_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)


def check_cost_margin(margin: float) -> float:
    """The cost margin (m) as a float; ConfigError unless a finite number ≥ 0."""
    if isinstance(margin, bool) or not isinstance(margin, int | float | np.floating):
        raise ConfigError(f"cost_margin must be a number of metres ≥ 0, got {margin!r}")
    if not (np.isfinite(margin) and margin >= 0):
        raise ConfigError(f"cost_margin must be finite and ≥ 0, got {margin!r}")
    return float(margin)


def check_reset_options(options: dict[str, Any] | None) -> dict[str, Any]:
    options = dict(options or {})
    unknown = sorted(set(options) - RESET_OPTIONS - {"reset_mask"})
    if unknown:
        raise ConfigError(
            f"reset option '{unknown[0]}' is unknown (allowed: {', '.join(sorted(RESET_OPTIONS))})"
        )
    return options


class DeconflictionEnv(gym.Env[np.ndarray, np.ndarray]):
    """Tactical deconfliction of one UAV among moving obstacles (paper §2, Appendix A).

    ## Description
    The UAV flies from a start near ``(0, 2, 5)`` to the goal ``(10, 10, 5.5)``. Its velocity
    is the interfered fluid dynamical system (IFDS) flow around the obstacles; each step the
    policy chooses the IFDS parameters (ρ0, σ0, ϑ) that shape that flow (eqs 1–3, A1–A9).
    The dynamics are deterministic given the episode's draw; the randomness is the start
    offset and, in the training scenario, which obstacle trajectory is flown.

    ## Action Space
    ``Box(-1, 1, (3,), float32)``, mapped affinely onto [0.1, 3] per parameter (values
    outside [−1, 1] are clipped; NaN raises ``ValueError``).

    | Index | Parameter | Meaning |
    |-------|-----------|---------|
    | 0 | ρ0 | repulsion response: larger turns away earlier |
    | 1 | σ0 | tangential response |
    | 2 | ϑ  | direction of the tangential flow on the obstacle's tangent plane (rad) |

    ## Observation Space
    ``Box(-1e4, 1e4, (9,), float32)`` (eq 4), from the *believed* position P (see
    ``navigation sensor`` below), for the obstacle nearest by surface distance:

    | Index | Observation |
    |-------|-------------|
    | 0–2 | goal − P |
    | 3–5 | obstacle centre − P |
    | 6–8 | obstacle velocity |

    ## Rewards
    With ``d`` the distance to the nearest obstacle centre after the move and ``R`` its
    protection radius: inside (``d ≤ R``) ``(d − R)/R − 1``; otherwise ``−|P − P_g| /
    |P_start − P_g|``, plus ``(d − (R + 0.4))/(R + 0.4) − 0.3`` in the threat zone, plus 3 on
    reaching the goal (eqs 5–8; weights in ``reward``).

    ## Starting State
    ``start + U(−1, 1)³``; the obstacle clock starts at 0; the heading points at the goal.

    ## Episode End
    Terminated when the goal is within ``goal_tolerance`` (0.2). Truncated after the
    scenario's ``max_steps`` (500). A collision does not end the episode. The step limit is
    part of the scenario (so that the vector env applies the same one), not a ``TimeLimit``
    wrapper.

    ## Info
    Episode-to-date metrics: ``conflicts`` (entries into a protection sphere),
    ``steps_in_conflict``, ``min_separation`` (smallest ``d − R``), ``reached_goal``,
    ``path_length``, ``steps``, ``total_reward``, and ``path_set``; and the step's ``cost``
    (Safety-Gymnasium's convention, for constrained learners): 1.0 when the UAV is inside a
    protection sphere after the step, or within ``cost_margin`` metres of one, else 0.0 (0.0
    after a reset). The reward is the paper's whatever the cost.

    ## Arguments
    * ``scenario``: ``"train"`` (1 sphere, R 1.5, library path drawn per episode), ``"test"``
      (4 spheres, R 1.0, fixed path subsets), a TOML/YAML file, or a :class:`Scenario`.
    * ``render_mode``: ``None`` or ``"rgb_array"`` (3D trajectory of the episode so far).
    * ``physics``: :class:`IFDSConstants` or a dict of its fields (e.g.
      ``{"kinematic_limits": False}``).
    * ``reward``: :class:`RewardParams` or a dict of its fields.
    * ``sensor``: a :class:`NavigationSensor` turning true into believed positions.
    * ``surveillance_attack``, ``track_check``: an attacker on the intruder reports and a
      plausibility check on them (:mod:`skyshield.envs.surveillance`).
    * ``cost_margin``: metres of separation below which a step costs (0: only inside a
      protection sphere).
    * ``traffic``: how the intruders move (:class:`~skyshield.envs.intruders.Traffic`), e.g.
      an encounter model's (:mod:`skyshield.envs.encounters`) or your own; None: the
      scenario's path library. An encounter ends at the traffic's ``end_step``.

    ``reset(options=...)`` takes ``path_set`` (index into the scenario's path sets) and
    ``start`` (exact start position) to replay a chosen episode.

    ## Version History
    * v0: initial version.
    """

    # Declared as gymnasium's Env declares it (an instance attribute there, not a ClassVar).
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012

    def __init__(
        self,
        scenario: str | Scenario = "train",
        render_mode: str | None = None,
        physics: IFDSConstants | dict[str, Any] | None = None,
        reward: RewardParams | dict[str, Any] | None = None,
        sensor: NavigationSensor | None = None,
        surveillance_attack: SurveillanceAttack | None = None,
        track_check: TrackCheck | None = None,
        traffic: Traffic | None = None,
        cost_margin: float = 0.0,
    ) -> None:
        self.cost_margin = check_cost_margin(cost_margin)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.sim = DeconflictionSim.from_options(
            scenario, 1, physics, reward, sensor, surveillance_attack, track_check, traffic
        )
        self.scenario = self.sim.scenario
        self.observation_space = observation_space()
        self.action_space = action_space()
        self._positions: list[np.ndarray] = []
        self._centres: list[np.ndarray] = []
        self._started = False
        self._cost = 0.0

    def set_navigation_sensor(self, sensor: NavigationSensor | None) -> None:
        """Install (or remove, with ``None``) the sensor; takes effect at the next reset."""
        self.sim.sensor = sensor

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = check_reset_options(options)
        self.sim.reset(
            np.ones(1, dtype=bool),
            [self.np_random],
            path_set=options.get("path_set"),
            start=options.get("start"),
        )
        self._started = True
        self._positions = [self.sim.position[0]]
        self._centres = [self.sim.obstacle_centres[0]]
        self._cost = 0.0
        return self.sim.observe()[0], self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise gym.error.ResetNeeded("call reset() before step()")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (ACT_DIM,):
            raise ValueError(f"action must have shape ({ACT_DIM},), got {action.shape}")
        reward, terminated, truncated = self.sim.step(action[None, :])
        self._cost = float(self.sim.cost(self.cost_margin)[0])
        self._positions.append(self.sim.position[0])
        self._centres.append(self.sim.obstacle_centres[0])
        return (
            self.sim.observe()[0],
            float(reward[0]),
            bool(terminated[0]),
            bool(truncated[0]),
            self._info(),
        )

    def _info(self) -> dict[str, Any]:
        info: dict[str, Any] = {k: v[0].item() for k, v in self.sim.metrics().items()}
        info["path_set"] = int(self.sim.path_set[0])
        info["cost"] = self._cost
        return info

    @property
    def trajectory(self) -> Trajectory:
        """The current episode so far, for :func:`skyshield.envs.render.plot_trajectory`."""
        return Trajectory(
            positions=np.array(self._positions),
            obstacle_centres=np.array(self._centres),
            radii=self.scenario.protection_radii,
            goal=np.asarray(self.scenario.goal, dtype=np.float64),
            goal_tolerance=self.scenario.goal_tolerance,
            title=f"{self.scenario.name} scenario, path set {int(self.sim.path_set[0])}",
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if not self._started:
            raise gym.error.ResetNeeded("call reset() before render()")
        return figure_to_rgb(plot_trajectory(self.trajectory))
