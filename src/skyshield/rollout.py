"""Batched rollouts: any :class:`~skyshield.policies.Policy`, many seeded episodes at once.

Episode ``k`` of ``rollout(policy, scenario, seeds)`` is exactly the episode a single
``DeconflictionEnv`` flies after ``reset(seed=seeds[k])`` with the same policy, so every
method evaluated on the same seeds sees the same episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from skyshield.envs.ifds import IFDSConstants
from skyshield.envs.intruders import Traffic
from skyshield.envs.render import Trajectory
from skyshield.envs.scenarios import Scenario
from skyshield.envs.simulator import ACT_DIM, DeconflictionSim, NavigationSensor, RewardParams
from skyshield.envs.surveillance import SurveillanceAttack, TrackCheck
from skyshield.policies import Policy, policy_hooks


@dataclass(frozen=True)
class EpisodeResult:
    """The metrics of one finished episode (see ``DeconflictionSim.metrics``)."""

    seed: int
    path_set: int
    total_reward: float
    conflicts: int
    steps_in_conflict: int
    conflict_free: bool
    min_separation: float
    reached_goal: bool
    path_length: float
    steps: int
    integrity_alarm: int = -1
    goal_distance: float = float("nan")

    def as_row(self) -> dict[str, Any]:
        return asdict(self)


EPISODE_FIELDS = tuple(f.name for f in fields(EpisodeResult))


def rollout(
    policy: Policy,
    scenario: str | Scenario,
    seeds: Sequence[int],
    *,
    physics: IFDSConstants | dict[str, Any] | None = None,
    reward: RewardParams | dict[str, Any] | None = None,
    sensor: NavigationSensor | None = None,
    surveillance_attack: SurveillanceAttack | None = None,
    track_check: TrackCheck | None = None,
    traffic: Traffic | None = None,
    capture: bool = False,
    progress: bool = False,
    on_step: Callable[[np.ndarray, np.ndarray], None] | None = None,
) -> tuple[list[EpisodeResult], list[Trajectory] | None]:
    """Fly one episode per seed, all in one batch, until every episode has ended.

    Args:
        policy: called once per step on the ``(B, 9)`` observations of all episodes.
        scenario: scenario name, file or object.
        seeds: one seed per episode.
        physics, reward, sensor: as for the environments.
        surveillance_attack, track_check: an attacker on the intruder reports and a
            plausibility check on them (:mod:`skyshield.envs.surveillance`).
        traffic: how the intruders move (:class:`~skyshield.envs.intruders.Traffic`: your
            own world, or the encounter model's); None: the scenario's path library.
        capture: also return each episode's :class:`Trajectory`.
        progress: show a progress bar of finished episodes.
        on_step: called after every step with the ``(B,)`` rewards and the mask of the
            episodes that flew the step (per-step accounting, e.g. a campaign's segments).

    Returns:
        The episodes' results in seed order, and their trajectories if ``capture``.

    A policy with a ``reset(num_envs)`` method (stateful policies: the meta-policy) has it
    called once before the first step; one with a ``set_live(mask)`` method is told before
    each step which episodes are still running (an attacked policy spends no attack on the
    others, whose actions are discarded); one with a ``feedback(onboard, live)`` method is
    given, after each step, the step's :class:`~skyshield.envs.simulator.OnboardFeedback`
    (from the UAV's own navigation data) and the mask of the episodes that flew it; one with
    a ``navigate(nav)`` method (a run-time assurance shield) is given, before each step, the
    step's :class:`~skyshield.envs.simulator.NavigationData`; one with a ``command()``
    method (a shield's escape) is asked after each ``predict`` for the ``(B, 3)`` velocities
    it commands directly instead of the flow's (a row of NaN: none; None: none at all),
    which the captured trajectories mark.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("rollout needs at least one seed")
    b = len(seeds)
    sim = DeconflictionSim.from_options(
        scenario, b, physics, reward, sensor, surveillance_attack, track_check, traffic
    )
    scenario = sim.scenario
    sim.reset(np.ones(b, dtype=bool), [seeding.np_random(s)[0] for s in seeds])
    positions, centres = [sim.position], [sim.obstacle_centres]
    done = np.zeros(b, dtype=bool)
    final: dict[str, np.ndarray] = {k: v.copy() for k, v in sim.metrics().items()}
    end_step = np.full(b, scenario.max_steps)
    bar = _progress_bar(b, progress)
    hooks = policy_hooks(policy)  # the stateful-policy protocol (skyshield.policies)
    if hooks.reset is not None:
        hooks.reset(b)
    obs = sim.observe()
    set_live, feedback, navigate, command = (
        hooks.set_live,
        hooks.feedback,
        hooks.navigate,
        hooks.command,
    )
    commanded: list[np.ndarray] = []
    while not done.all():
        if set_live is not None:
            set_live(~done)
        if navigate is not None:
            navigate(sim.navigation())
        actions = np.asarray(policy.predict(obs, deterministic=True), dtype=np.float64)
        if actions.shape != (b, ACT_DIM):
            raise ValueError(
                f"policy returned actions of shape {actions.shape}, expected ({b}, {ACT_DIM})"
            )
        velocities = command() if command is not None else None
        if velocities is not None:
            velocities = np.where(done[:, None], np.nan, velocities)
        # Finished episodes keep flying (batched), but their results are frozen.
        rewards, terminated, truncated = sim.step(np.where(done[:, None], 0.0, actions), velocities)
        if on_step is not None:
            on_step(rewards, ~done)
        if feedback is not None:
            feedback(sim.onboard_feedback(), ~done)
        obs = sim.observe()
        if capture:
            positions.append(sim.position)
            centres.append(sim.obstacle_centres)
            commanded.append(
                np.zeros(b, dtype=bool)
                if velocities is None
                else np.asarray(np.isfinite(velocities).all(axis=1))
            )
        ended = (terminated | truncated) & ~done
        if ended.any():
            for key, value in sim.metrics().items():
                final[key][ended] = value[ended]
            end_step[ended] = sim.steps[ended]
            done |= ended
            if bar is not None:
                bar.update(int(ended.sum()))
    if bar is not None:
        bar.close()
    results = _results(seeds, sim.path_set, final)
    if not capture:
        return results, None
    return results, _trajectories(scenario, results, positions, centres, end_step, commanded)


def _results(
    seeds: Sequence[int], path_set: np.ndarray, final: dict[str, np.ndarray]
) -> list[EpisodeResult]:
    """One :class:`EpisodeResult` per episode from the metrics frozen at its end."""
    return [
        EpisodeResult(
            seed=seeds[k],
            path_set=int(path_set[k]),
            total_reward=float(final["total_reward"][k]),
            conflicts=int(final["conflicts"][k]),
            steps_in_conflict=int(final["steps_in_conflict"][k]),
            conflict_free=bool(final["conflicts"][k] == 0),
            min_separation=float(final["min_separation"][k]),
            reached_goal=bool(final["reached_goal"][k]),
            path_length=float(final["path_length"][k]),
            steps=int(final["steps"][k]),
            integrity_alarm=int(final["integrity_alarm"][k]),
            goal_distance=float(final["goal_distance"][k]),
        )
        for k in range(len(seeds))
    ]


def _trajectories(
    scenario: Scenario,
    results: Sequence[EpisodeResult],
    positions: Sequence[np.ndarray],
    centres: Sequence[np.ndarray],
    end_step: np.ndarray,
    commanded: Sequence[np.ndarray],
) -> list[Trajectory]:
    """Each episode's path up to its last step, titled with its metrics."""
    pos, cen = np.stack(positions), np.stack(centres)  # (T + 1, B, 3), (T + 1, B, N, 3)
    escape = np.stack(commanded) if commanded else np.zeros((0, len(results)), dtype=bool)
    return [
        Trajectory(
            positions=pos[: end_step[k] + 1, k],
            obstacle_centres=cen[: end_step[k] + 1, k],
            radii=scenario.protection_radii,
            goal=np.asarray(scenario.goal, dtype=np.float64),
            goal_tolerance=scenario.goal_tolerance,
            commanded=escape[: end_step[k], k] if escape.any() else None,
            title=(
                f"{scenario.name} scenario, seed {r.seed}, {_draw_name(scenario, r.path_set)}: "
                f"reward {r.total_reward:.1f}, {r.conflicts} conflicts, "
                f"min separation {r.min_separation:+.2f} m"
            ),
        )
        for k, r in enumerate(results)
    ]


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="episode", desc="flying", leave=False)


def _draw_name(scenario: Scenario, draw: int) -> str:
    """What an episode drew, as a figure names it: its path set, or its intruder class."""
    if scenario.encounters is not None:
        from skyshield.envs.encounters import INTRUDER_CLASSES

        return f"{INTRUDER_CLASSES[draw]} intruders"
    return f"path set {draw}"
