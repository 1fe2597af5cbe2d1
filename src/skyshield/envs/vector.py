"""A natively batched vector env over the same kernel as the single env.

``gymnasium.make_vec("skyshield/Deconfliction-v0", num_envs=1024)`` returns it. All ``num_envs``
episodes advance in one call of the IFDS kernel; there is no per-env Python loop except the
few random draws at an episode's reset.

Seeding: ``reset(seed=s)`` seeds env ``i`` with ``s + i`` (a list gives each env's seed), and
env ``i`` then reproduces a single :class:`DeconflictionEnv` reset with that seed, episode after
episode, because each env owns its generator and draws from it exactly as the single env does
(the realistic sensors too: :class:`~skyshield.envs.sensors.EnvStreams`). The draws are
identical; the trajectories agree to rounding (SIMD loops may treat the last bits of batches
of different sizes differently; see ``docs/environment.md``). A GNSS spoofer given as
``sensor`` is the exception: it draws from one generator of its own for the whole batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.error import ResetNeeded
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from skyshield.envs.deconfliction import (
    action_space,
    check_cost_margin,
    check_reset_options,
    observation_space,
)
from skyshield.envs.ifds import IFDSConstants
from skyshield.envs.intruders import Traffic
from skyshield.envs.scenarios import Scenario
from skyshield.envs.simulator import ACT_DIM, DeconflictionSim, NavigationSensor, RewardParams
from skyshield.envs.surveillance import SurveillanceAttack, TrackCheck
from skyshield.errors import ConfigError


class DeconflictionVectorEnv(VectorEnv):
    """``num_envs`` deconfliction episodes stepped together (Gymnasium vector API).

    Args:
        num_envs: number of parallel episodes.
        scenario, physics, reward, sensor, surveillance_attack, track_check, traffic,
            cost_margin: as for :class:`DeconflictionEnv`.
        autoreset_mode: ``NEXT_STEP`` (Gymnasium's default: the step after an episode ends
            returns the first observation of the next one, with reward 0, and ignores the
            action), ``SAME_STEP`` (the step that ends an episode already returns the next
            episode's first observation; the last one is in ``info["final_obs"]`` and its
            info in ``info["final_info"]``, valid where ``info["_final_obs"]``), or
            ``DISABLED`` (reset finished envs yourself with
            ``reset(options={"reset_mask": mask})``).

    ``info`` holds, for every env, the episode-to-date metrics of :class:`DeconflictionEnv`
    and the step's ``cost`` as arrays (each with its ``_key`` mask, all true); an env whose
    step was a ``NEXT_STEP`` reset costs 0, and under ``SAME_STEP`` the ending step's cost is
    in ``info["cost"]`` and ``info["final_info"]["cost"]`` alike.
    """

    # Declared as gymnasium's VectorEnv declares it: __init__ replaces it per instance.
    metadata: dict[str, Any] = {  # noqa: RUF012
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }

    def __init__(
        self,
        num_envs: int = 1,
        scenario: str | Scenario = "train",
        physics: IFDSConstants | dict[str, Any] | None = None,
        reward: RewardParams | dict[str, Any] | None = None,
        sensor: NavigationSensor | None = None,
        surveillance_attack: SurveillanceAttack | None = None,
        track_check: TrackCheck | None = None,
        traffic: Traffic | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        cost_margin: float = 0.0,
    ) -> None:
        self.cost_margin = check_cost_margin(cost_margin)
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ConfigError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ConfigError("the vector env does not render; use the single env")
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ConfigError(
                f"autoreset_mode must be one of {', '.join(m.value for m in AutoresetMode)}, "
                f"got {autoreset_mode!r}"
            ) from None
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.num_envs = int(num_envs)
        self.sim = DeconflictionSim.from_options(
            scenario,
            self.num_envs,
            physics,
            reward,
            sensor,
            surveillance_attack,
            track_check,
            traffic,
        )
        self.scenario = self.sim.scenario
        self.single_observation_space = observation_space()
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._rngs: list[np.random.Generator] = [
            seeding.np_random()[0] for _ in range(self.num_envs)
        ]
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._started = False
        self._cost = np.zeros(self.num_envs)

    def _seed(self, seed: int | Sequence[int | None] | None) -> None:
        if seed is None:
            seeds: Sequence[int | None] = [None] * self.num_envs
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
        self._rngs = [seeding.np_random(s)[0] for s in seeds]

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        options = check_reset_options(options)
        mask = options.get("reset_mask")
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
            if seed is not None or not self._started:
                self._seed(seed)
        else:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must have shape ({self.num_envs},)")
            if seed is not None:
                raise ValueError("give either seed or reset_mask, not both")
        self.sim.reset(
            mask, self._rngs, path_set=options.get("path_set"), start=options.get("start")
        )
        self._needs_reset[mask] = False
        self._started = True
        self._cost[mask] = 0.0
        return self.sim.observe(), self._infos()

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise ResetNeeded("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, ACT_DIM):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, {ACT_DIM}), got {actions.shape}"
            )
        mode = self.autoreset_mode
        if mode == AutoresetMode.DISABLED and self._needs_reset.any():
            raise ResetNeeded("envs ended; reset them with reset(options={'reset_mask': ...})")
        restart = self._needs_reset.copy() if mode == AutoresetMode.NEXT_STEP else None
        if restart is not None and restart.any():
            actions = np.where(restart[:, None], 0.0, actions)  # ignored, but must not be NaN
        rewards, terminations, truncations = self.sim.step(actions)
        self._cost = self.sim.cost(self.cost_margin)
        done = terminations | truncations
        infos: dict[str, Any] = {}
        if restart is not None and restart.any():
            self.sim.reset(restart, self._rngs)
            rewards = np.where(restart, 0.0, rewards)
            self._cost = np.where(restart, 0.0, self._cost)
            terminations, truncations = terminations & ~restart, truncations & ~restart
            done = terminations | truncations
        if mode == AutoresetMode.SAME_STEP and done.any():
            infos["final_obs"] = self.sim.observe()
            infos["_final_obs"] = done.copy()
            infos["final_info"] = self._infos()
            infos["_final_info"] = done.copy()
            self.sim.reset(done, self._rngs)
            done = np.zeros_like(done)
        self._needs_reset = done
        infos.update(self._infos())
        return self.sim.observe(), rewards, terminations, truncations, infos

    def _infos(self) -> dict[str, Any]:
        infos: dict[str, Any] = self.sim.metrics()
        infos["path_set"] = self.sim.path_set.copy()
        infos["cost"] = self._cost.copy()
        mask = np.ones(self.num_envs, dtype=bool)
        for key in list(infos):
            infos[f"_{key}"] = mask
        return infos
