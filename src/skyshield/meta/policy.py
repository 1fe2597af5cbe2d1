"""The switching meta-policy: a Policy over the ensemble whose acting member a bandit picks.

Arms are ``[DDPG reference, AR-DDPG members…]`` (eq 19). Every ``switch_every`` steps of an
env its sampler picks the member that acts for the next ``switch_every`` steps, from what it
has seen before that step (so the choice is known before the step's observation arrives:
:meth:`MetaPolicy.next_arms`, which a white-box attacker that knows the switcher uses):

* ``calibrated`` (the paper): the sampler starts from the posterior learned in calibration
  and is only sampled from (no test-time reward exists);
* ``online``: before picking, the played arm is rewarded with a Bernoulli draw of its
  p_true measured now — a self-induced Frank–Wolfe shift on the env's last ``window``
  (finite) observations — and the sampler is updated. Nothing is retrained.
* ``adaptive`` (beyond the paper; docs/meta-policy.md has the measurements behind it). With
  a :class:`~skyshield.meta.conditions.ConditionTable` (``conditions``): the input-consistency
  detector reads the condition (clean, or PGD at a budget) off the env's live window, and the
  arm the table rates best in that condition acts. Without one: before picking, the played
  arm is rewarded with how it actually flew over its interval, as the UAV's own navigation
  data tell it (:meth:`feedback`; the rollout supplies it), the bounded reward
  ``½ clip(mean progress / 2, 0, 1) + ½ mean clearance`` of :func:`interval_reward`. The
  sampler starts from whatever evidence it is given (the campaigns give a fresh change-point
  sampler; ``skyshield calibrate`` the calibration posterior of ``--sampler``), and a
  change-point sampler (``glr-klucb``, ``m-ucb``, ``cusum-ucb``) forgets an arm's past when
  its rewards change.

With ``carry_over = True`` (a *mission*: :mod:`skyshield.evaluation.campaign`) a reset for
the same number of envs starts new flights but keeps what every env's sampler has learned,
and the feedback of a flight's last interval rewards its arm at the next flight's first
decision. ``decisions`` logs every decision as ``(env, clock, arm)`` arrays.

Each env of a batch has its own sampler, window and clock (``reset(num_envs)``; a batch of a
new size resets automatically).

**Non-finite observations** never reach a network: such an env keeps the last action it was
given (the last safe one) or, before its first finite observation, flies the fixed-parameter
IFDS planner's action; its window and clock are untouched. ``nonfinite_steps`` counts them.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.agents.checkpoint import document_header, read_document
from skyshield.agents.policy import TrainedAgent
from skyshield.envs.simulator import OBS_DIM, OnboardFeedback
from skyshield.errors import CheckpointError, ConfigError
from skyshield.io import atomic_write_text
from skyshield.meta.conditions import ConditionTable, consistency_statistic
from skyshield.meta.registry import MODES, make_sampler, sampler_from_state
from skyshield.meta.samplers import Sampler
from skyshield.meta.shift import (
    K_MULT,
    SelfInducedValues,
    segment_shifts,
    true_probabilities,
)
from skyshield.policies import FixedIFDSPlanner, check_observation_batch

#: The adaptive mode's reward scales (``MetaPolicy(reward_scale=…)``).
REWARD_SCALES = ("standardised", "raw")
#: Interval rewards a UAV collects before they are standardised (until then: ½).
STANDARDISE_AFTER = 5

META_FILE = "meta.json"
META_FORMAT = "skyshield-meta-policy"


class MetaPolicy:
    """Args:
    reference: the DDPG reference agent (arm 0, and the self-induced attack's model).
    members: the AR-DDPG members.
    sampler: a configured sampler (its statistics are the starting posterior).
    mode: ``calibrated``, ``online`` or ``adaptive``.
    switch_every: env steps between decisions.
    window: live observations used per online shift estimate.
    eps: online self-induced attack budget (normalised units); fw_steps its iterations.
    k_mult: eq 20.
    seed: seed of the online Bernoulli draws and the attack.
    reward_scale: adaptive mode: ``standardised`` (default) feeds the sampler each interval
        reward standardised by the running mean and sd of this UAV's interval rewards so far,
        ``½ + (u − mean)/(4 sd)`` clipped to [0, 1], so that the samplers' Bernoulli
        confidence bounds fit rewards whose spread is a few hundredths; ``raw`` feeds
        :func:`interval_reward` as it is.
    conditions: adaptive mode: a :class:`~skyshield.meta.conditions.ConditionTable`. With
        one, each decision flies the arm the table rates best in the condition that the
        input-consistency detector reads off the env's live window (the sampler is not
        consulted); without, the sampler picks, rewarded with the onboard feedback.
    """

    def __init__(
        self,
        reference: TrainedAgent,
        members: Sequence[TrainedAgent],
        sampler: Sampler,
        mode: str = "calibrated",
        switch_every: int = 10,
        window: int = 32,
        eps: float = 1.0,
        fw_steps: int = 10,
        k_mult: float = K_MULT,
        seed: int = 0,
        reward_scale: str = "standardised",
        conditions: ConditionTable | None = None,
    ) -> None:
        if reward_scale not in REWARD_SCALES:
            raise ConfigError(
                f"reward_scale must be one of {', '.join(REWARD_SCALES)}, got {reward_scale!r}"
            )
        self.reward_scale = reward_scale
        self.conditions = conditions
        if mode not in MODES:
            raise ConfigError(f"meta-policy mode must be one of {', '.join(MODES)}, got {mode!r}")
        if switch_every < 1 or window < 1 or fw_steps < 1 or eps < 0:
            raise ConfigError("switch_every, window and fw_steps must be ≥ 1 and eps ≥ 0")
        self.arms = [reference, *members]
        if sampler.num_arms != len(self.arms):
            raise ConfigError(
                f"the sampler has {sampler.num_arms} arms, the ensemble {len(self.arms)}"
            )
        self.reference, self.members = reference, list(members)
        self.sampler, self.mode = sampler, mode
        self.switch_every, self.window, self.eps, self.fw_steps = (
            switch_every,
            window,
            eps,
            fw_steps,
        )
        self.k_mult, self.seed = k_mult, seed
        if conditions is not None and conditions.arms != self.arm_names:
            raise ConfigError(
                f"the condition table's arms {conditions.arms} are not the ensemble's "
                f"{self.arm_names}"
            )
        if conditions is not None and conditions.window > window:
            raise ConfigError(
                f"the condition table's detector reads {conditions.window} observations, "
                f"more than the window of {window}"
            )
        self._detector_std = reference.obs_std.numpy().astype(np.float64)
        self._fallback = FixedIFDSPlanner().predict(np.zeros(OBS_DIM))
        self.nonfinite_steps = 0
        self.num_envs = 0
        # The online shift's attack and values of every arm (built at the first decision).
        self._shift_values: SelfInducedValues | None = None
        self.carry_over = False
        self.reset(1)

    @property
    def arm_names(self) -> list[str]:
        return [a.name for a in self.arms]

    def reset(self, num_envs: int) -> None:
        """Fresh per-env state for ``num_envs`` envs (samplers start from the posterior);
        with :attr:`carry_over`, new flights for the same envs (the samplers keep learning)."""
        mission = self.carry_over and int(num_envs) == self.num_envs and self.num_envs > 0
        self.num_envs = int(num_envs)
        if not mission:
            self.samplers = []
            for i in range(self.num_envs):
                s = copy.deepcopy(self.sampler)
                s.rng = np.random.default_rng([self.sampler.seed, i])
                self.samplers.append(s)
            self.rng = np.random.default_rng(self.seed)
            self.current = np.zeros(self.num_envs, dtype=np.int64)
            self.has_acted = np.zeros(self.num_envs, dtype=bool)
            self.attack_calls = 0
            self.decisions: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
            # (envs, clock, condition) per decision with a condition table
            self.detected: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
            # The acting arm's onboard feedback since the last decision (adaptive mode).
            self.interval_progress = np.zeros(self.num_envs)
            self.interval_clearance = np.zeros(self.num_envs)
            self.interval_steps = np.zeros(self.num_envs, dtype=np.int64)
            # Running mean and sum of squared deviations of each UAV's interval rewards.
            self.reward_count = np.zeros(self.num_envs, dtype=np.int64)
            self.reward_mean = np.zeros(self.num_envs)
            self.reward_m2 = np.zeros(self.num_envs)
        self.clock = np.zeros(self.num_envs, dtype=np.int64)
        self.last_action = np.tile(self._fallback, (self.num_envs, 1))
        self.decided_at = np.full(self.num_envs, -1, dtype=np.int64)
        self.history = np.zeros((self.num_envs, self.window, OBS_DIM))
        self.filled = np.zeros(self.num_envs, dtype=np.int64)

    def feedback(self, onboard: OnboardFeedback, live: np.ndarray) -> None:
        """Accumulate the acting arm's onboard feedback of the step just flown (the rollout's
        hook; rows not ``live``, or with non-finite values, are ignored). Only the adaptive
        mode without a condition table reads it."""
        if self.mode != "adaptive" or self.conditions is not None:
            return
        progress = np.asarray(onboard.progress, dtype=np.float64)
        clearance = np.asarray(onboard.clearance, dtype=np.float64)
        if progress.shape != (self.num_envs,) or clearance.shape != (self.num_envs,):
            return  # not this batch's feedback (a rollout of another size)
        rows = np.asarray(live, dtype=bool) & np.isfinite(progress) & np.isfinite(clearance)
        self.interval_progress[rows] += progress[rows]
        self.interval_clearance[rows] += clearance[rows]
        self.interval_steps[rows] += 1

    # ----------------------------------------------------------------- decisions
    def online_probabilities(self, envs: np.ndarray) -> np.ndarray:
        """p_true ``(len(envs), K)`` from a self-induced shift on each env's window."""
        from skyshield.attacks.gradient import FrankWolfeAttack

        counts = np.minimum(self.filled[envs], self.window)
        states = np.concatenate([self.history[e, :c] for e, c in zip(envs, counts, strict=True)])
        attack = FrankWolfeAttack(self.eps, steps=self.fw_steps, seed=self.seed + self.attack_calls)
        self.attack_calls += 1
        if self._shift_values is None:  # built once: every decision reuses it
            self._shift_values = SelfInducedValues(self.reference, self.members)
        clean, attacked = self._shift_values(states, attack)
        shifts = segment_shifts(clean, attacked, counts)  # eqs 15-19, one window per env
        return np.stack([true_probabilities(d, self.k_mult) for d in shifts])

    def _decide(self, envs: np.ndarray) -> None:
        if self.mode == "adaptive" and self.conditions is None:
            ready = envs[self.has_acted[envs] & (self.interval_steps[envs] > 0)]
            for e in ready:
                steps = self.interval_steps[e]
                reward = interval_reward(
                    self.interval_progress[e] / steps, self.interval_clearance[e] / steps
                )
                self.samplers[e].update(int(self.current[e]), self._scaled(e, reward))
            self.interval_progress[envs] = 0.0
            self.interval_clearance[envs] = 0.0
            self.interval_steps[envs] = 0
        if self.mode == "online":
            ready = envs[(self.filled[envs] > 0) & self.has_acted[envs]]
            if ready.size:
                p = self.online_probabilities(ready)
                for row, e in enumerate(ready):
                    arm = int(self.current[e])
                    self.samplers[e].update(arm, float(self.rng.random() < p[row, arm]))
        if self.mode == "adaptive" and self.conditions is not None:
            found = np.array([self.conditions.condition(self.detector_statistic(e)) for e in envs])
            self.current[envs] = [self.conditions.best_arm(c) for c in found]
            self.detected.append((envs.copy(), self.clock[envs].copy(), found))
        else:
            for e in envs:
                self.current[e] = self.samplers[e].select()
        self.decisions.append((envs.copy(), self.clock[envs].copy(), self.current[envs].copy()))

    def detector_statistic(self, env: int) -> float:
        """The input-consistency statistic of ``env``'s last observations (as many as the
        condition table was calibrated with; oldest first)."""
        reads = self.window if self.conditions is None else self.conditions.window
        count = int(min(self.filled[env], reads))
        slots = (self.filled[env] - count + np.arange(count)) % self.window
        return consistency_statistic(self.history[env, slots], self._detector_std)

    def _scaled(self, env: int, reward: float) -> float:
        """The sampler's reward for ``reward`` (see ``reward_scale``); updates the stats."""
        n = self.reward_count[env] = self.reward_count[env] + 1
        delta = reward - self.reward_mean[env]
        self.reward_mean[env] += delta / n
        self.reward_m2[env] += delta * (reward - self.reward_mean[env])
        if self.reward_scale == "raw":
            return reward
        if n < STANDARDISE_AFTER:
            return 0.5
        sd = math.sqrt(self.reward_m2[env] / (n - 1))
        if sd <= 1e-12:
            return 0.5
        return min(max(0.5 + (reward - self.reward_mean[env]) / (4.0 * sd), 0.0), 1.0)

    def next_arms(self, obs: np.ndarray) -> np.ndarray:
        """The arm that will act on each row of ``predict(obs)`` (−1 for non-finite rows).

        Decisions due at this step are taken now, from the observations seen before it
        (calling it again, or ``predict`` after it, does not decide twice).
        """
        batch, _ = check_observation_batch(obs)
        if batch.shape[0] != self.num_envs:
            self.reset(batch.shape[0])
        rows = np.flatnonzero(np.isfinite(batch).all(axis=1))
        due = rows[
            (self.clock[rows] % self.switch_every == 0)
            & (self.decided_at[rows] != self.clock[rows])
        ]
        if due.size:
            self._decide(due)
            self.decided_at[due] = self.clock[due]
        arms = np.full(batch.shape[0], -1, dtype=np.int64)
        arms[rows] = self.current[rows]
        return arms

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        batch, single = check_observation_batch(obs)
        self.next_arms(batch)
        finite = np.isfinite(batch).all(axis=1)
        self.nonfinite_steps += int((~finite).sum())
        rows = np.flatnonzero(finite)
        if rows.size:
            slot = self.filled[rows] % self.window
            self.history[rows, slot] = batch[rows]
            self.filled[rows] += 1
            self.clock[rows] += 1
        actions = self.last_action.copy()
        for k, agent in enumerate(self.arms):
            chosen = rows[self.current[rows] == k]
            if chosen.size:
                actions[chosen] = agent.predict(batch[chosen])
        self.last_action[rows] = actions[rows]
        self.has_acted[rows] = True
        return actions[0] if single else actions

    def __repr__(self) -> str:
        return (
            f"MetaPolicy({self.sampler.name}, {self.mode}, {len(self.arms)} arms, "
            f"switch every {self.switch_every})"
        )

    # --------------------------------------------------------------------- files
    def save(self, directory: str | Path) -> Path:
        """``meta.json`` plus a copy of every arm under ``members/`` (self-contained)."""
        directory = Path(directory)
        names = []
        for agent in self.arms:
            agent.save(directory / "members" / agent.name)
            names.append(agent.name)
        meta = {
            **document_header(META_FORMAT),
            "arms": names,
            "mode": self.mode,
            "switch_every": self.switch_every,
            "window": self.window,
            "eps": self.eps,
            "fw_steps": self.fw_steps,
            "k_mult": self.k_mult,
            "seed": self.seed,
            "reward_scale": self.reward_scale,
            "conditions": None if self.conditions is None else self.conditions.to_dict(),
            "sampler": self.sampler.state(),
        }
        return atomic_write_text(directory / META_FILE, json.dumps(meta, indent=2) + "\n")

    @classmethod
    def load(cls, directory: str | Path, mode: str | None = None) -> MetaPolicy:
        """Read a saved meta-policy (CheckpointError on any problem); ``mode`` overrides."""
        directory = Path(directory)
        path = directory / META_FILE
        if not path.is_file():
            raise CheckpointError(f"'{directory}' holds no meta-policy ({META_FILE})")
        meta = read_document(path, META_FORMAT)
        try:
            arms = [TrainedAgent.load(directory / "members" / name) for name in meta["arms"]]
            sampler = sampler_from_state(meta["sampler"])
            return cls(
                arms[0],
                arms[1:],
                sampler,
                mode or meta["mode"],
                int(meta["switch_every"]),
                int(meta["window"]),
                float(meta["eps"]),
                int(meta["fw_steps"]),
                float(meta["k_mult"]),
                int(meta["seed"]),
                str(meta.get("reward_scale", "standardised")),
                None
                if meta.get("conditions") is None
                else ConditionTable.from_dict(meta["conditions"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"'{path}': bad metadata ({exc})") from None


def interval_reward(mean_progress: float, mean_clearance: float) -> float:
    """The adaptive mode's bounded bandit reward of one switch interval, in [0, 1]:
    ``½ clip(mean progress / 2, 0, 1) + ½ mean clearance`` (:class:`OnboardFeedback`'s
    terms). Progress 1 is the attractive flow's own speed towards the goal; trained members
    fly at 1.0–1.15 clean, and the reward's path term is what separates them there, while
    the clearance term is what an attack on their parameters costs (docs/meta-policy.md has
    the measurements). 0 for an interval spent inside a protection sphere without progress."""
    progress = min(max(float(mean_progress) / 2.0, 0.0), 1.0)
    return 0.5 * progress + 0.5 * min(max(float(mean_clearance), 0.0), 1.0)


def build_meta_policy(
    reference: TrainedAgent,
    members: Sequence[TrainedAgent],
    sampler_name: str = "dts",
    posterior: dict[str, Any] | None = None,
    seed: int = 0,
    sampler_params: dict[str, Any] | None = None,
    **kwargs,
) -> MetaPolicy:
    """A meta-policy with a fresh sampler (its own ``sampler_params``), or the calibrated
    ``posterior`` (a sampler state); ``kwargs`` go to :class:`MetaPolicy`."""
    if posterior is not None:
        sampler = sampler_from_state(posterior)
    else:
        sampler = make_sampler(sampler_name, 1 + len(members), seed=seed, **(sampler_params or {}))
    return MetaPolicy(reference, members, sampler, seed=seed, **kwargs)


def load_policy(directory: str | Path):
    """A trained agent or a meta-policy, whichever ``directory`` holds."""
    directory = Path(directory)
    if (directory / META_FILE).is_file():
        return MetaPolicy.load(directory)
    return TrainedAgent.load(directory)


__all__ = ["MODES", "MetaPolicy", "build_meta_policy", "interval_reward", "load_policy"]
