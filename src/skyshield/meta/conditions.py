"""Which member to fly in which situation: an onboard attack detector and a condition table.

The adaptive meta-policy's default signal (docs/meta-policy.md has the measurements that
chose it):

* **Input-consistency detector** — from the network input alone. A UAV's observation moves
  smoothly from step to step (the goal and the intruders drift by one step of flight), so
  its second difference ``z_t − 2 z_{t−1} + z_{t−2}`` (``z``: the observation in the DDPG
  reference's normalised units) is near zero; a perturbation drawn afresh at every step, as
  PGD's is, adds up to ``4ε`` to it. The statistic is the median over the last ``window``
  observations (10 by default: one decision interval, so that a change is read within about
  half an interval) of ``‖z_t − 2 z_{t−1} + z_{t−2}‖∞`` (the median ignores the jump when
  the nearest intruder changes). Measured on seed 0's DDPG, 10-step windows: clean 0.02
  median (95th percentile 0.11), PGD ε 0.25 0.50 (5th percentile 0.21), ε 1 2.1, ε 2 4.7.
* **Condition table** — calibration flights of every arm alone, clean and under white-box
  PGD at each ε of the grid (the attacker who knows the defence), on episodes disjoint from
  evaluation's: the mean reward of each arm in each condition; and the detector's clean
  threshold (a high quantile of its clean windows) and its slope (statistic per unit ε).

At a decision the detector's statistic gives a condition — clean below the threshold, else
the grid ε nearest to ``statistic / slope`` — and the table the arm best in that condition.

What the detector cannot see: a perturbation that changes slowly from step to step (a
temporally smooth attack), which would also be a weaker one within the same ε; GNSS spoofing
(the observation stays consistent, it is the position fix that lies).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.errors import CheckpointError, ConfigError
from skyshield.io import atomic_write_text

CONDITIONS_FILE = "conditions.json"
#: Seed of the first calibration-flight episode (disjoint from evaluation and campaigns).
CONDITION_SEED = 4_000_000
#: Observations the detector reads by default: one decision interval of the paper's setup.
DETECTOR_WINDOW = 10
#: Quantile of the clean detector statistic taken as the threshold.
CLEAN_QUANTILE = 0.99


def consistency_statistic(window: np.ndarray, std: np.ndarray) -> float:
    """Median over ``window`` ``(T, 9)`` (raw observations, oldest first) of the L∞ norm of
    the normalised second difference; 0 with fewer than 3 observations."""
    if window.shape[0] < 3:
        return 0.0
    z = window / std
    second = np.abs(z[2:] - 2.0 * z[1:-1] + z[:-2]).max(axis=1)
    return float(np.median(second))


@dataclass
class ConditionTable:
    """Mean reward of each arm per condition, and the detector's calibration.

    ``eps[0] = 0`` is the clean condition; ``rewards`` is ``(len(eps), len(arms))``.
    """

    arms: list[str]
    eps: list[float]
    rewards: np.ndarray
    threshold: float
    slope: float
    episodes: int = 0
    window: int = 10

    def condition(self, statistic: float) -> int:
        """The condition index the detector's ``statistic`` points to: clean up to the
        threshold, else the budget nearest ``statistic / slope``; beyond the largest budget
        (or where the statistic overflowed) the largest."""
        if statistic <= self.threshold or len(self.eps) == 1:
            return 0
        attacked = np.asarray(self.eps[1:])
        budget = statistic / self.slope
        if not np.isfinite(budget) or budget >= attacked.max():
            return 1 + int(np.argmax(attacked))
        return 1 + int(np.argmin(np.abs(attacked - budget)))

    def best_arm(self, condition: int) -> int:
        return int(np.argmax(self.rewards[condition]))

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "skyshield-conditions",
            "arms": self.arms,
            "eps": self.eps,
            "rewards": self.rewards.tolist(),
            "best": [self.arms[self.best_arm(c)] for c in range(len(self.eps))],
            "threshold": self.threshold,
            "slope": self.slope,
            "episodes": self.episodes,
            "window": self.window,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ConditionTable:
        try:
            table = cls(
                [str(a) for a in data["arms"]],
                [float(e) for e in data["eps"]],
                np.asarray(data["rewards"], dtype=np.float64),
                float(data["threshold"]),
                float(data["slope"]),
                int(data.get("episodes", 0)),
                int(data["window"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"bad condition table ({exc})") from None
        if (
            table.rewards.shape != (len(table.eps), len(table.arms))
            or not np.isfinite(table.rewards).all()
            or table.eps[0] != 0.0
            or not table.slope > 0
            or not table.threshold >= 0
            or table.window < 3
        ):
            raise CheckpointError(
                "bad condition table (shapes, finiteness, eps[0] = 0, slope, window ≥ 3)"
            )
        return table

    def save(self, directory: str | Path) -> Path:
        return atomic_write_text(
            Path(directory) / CONDITIONS_FILE, json.dumps(self.to_dict(), indent=2) + "\n"
        )

    @classmethod
    def load(cls, directory: str | Path) -> ConditionTable:
        path = Path(directory) / CONDITIONS_FILE
        if not path.is_file():
            raise CheckpointError(f"'{directory}' holds no condition table ({CONDITIONS_FILE})")
        try:
            data = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"'{path}': not JSON ({exc})") from None
        return cls.from_dict(data)


class _Recorder:
    """A policy that records the observations it is given (for the detector's statistics)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.seen: list[np.ndarray] = []

    def reset(self, num_envs: int) -> None:
        self.seen = []

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        self.seen.append(np.array(obs, dtype=np.float64))
        return self.inner.predict(obs, deterministic)


def _window_statistics(
    seen: list[np.ndarray], steps: Sequence[int], std: np.ndarray, window: int, every: int
) -> list[float]:
    """The detector statistic at every decision point of every episode of a rollout (while
    the episode runs: episode ``b`` lasted ``steps[b]`` steps)."""
    obs = np.stack(seen)  # (T, B, 9)
    out = []
    for t in range(every, obs.shape[0], every):
        part = obs[max(0, t - window) : t]
        out += [
            consistency_statistic(part[:, b], std) for b in range(obs.shape[1]) if t <= steps[b]
        ]
    return out


def calibrate_conditions(
    reference,
    members: Sequence,
    scenario: str,
    eps: Sequence[float],
    *,
    episodes: int = 20,
    pgd_steps: int = 50,
    window: int = DETECTOR_WINDOW,
    switch_every: int = 10,
    seed: int = 0,
) -> ConditionTable:
    """Fly every arm alone clean and under white-box PGD at each ``eps`` on ``episodes``
    calibration episodes; returns the condition table (see the module docstring)."""
    from skyshield.attacks import AttackedPolicy, PGDAttack
    from skyshield.rollout import rollout

    if window < 3 or episodes < 1:
        raise ConfigError(f"the detector needs a window ≥ 3 and episodes ≥ 1, got {window}")
    arms = [reference, *members]
    seeds = [CONDITION_SEED + seed * episodes + k for k in range(episodes)]
    std = reference.obs_std.numpy().astype(np.float64)
    grid = [0.0, *(float(e) for e in eps)]
    rewards = np.zeros((len(grid), len(arms)))
    clean_stats: list[float] = []
    slopes: list[float] = []
    for c, e in enumerate(grid):
        for k, arm in enumerate(arms):
            recorder = _Recorder(arm)
            policy = (
                recorder
                if e == 0.0
                else AttackedPolicy(
                    recorder, PGDAttack(e, steps=pgd_steps, seed=seed * 100 + c), target=arm
                )
            )
            results, _ = rollout(policy, scenario, seeds)
            rewards[c, k] = np.mean([r.total_reward for r in results])
            stats = _window_statistics(
                recorder.seen, [r.steps for r in results], std, window, switch_every
            )
            if e == 0.0:
                clean_stats += stats
            else:
                slopes += [s / e for s in stats]
    threshold = float(np.quantile(clean_stats, CLEAN_QUANTILE)) if clean_stats else 0.0
    slope = float(np.median(slopes)) if slopes else 1.0
    return ConditionTable([a.name for a in arms], grid, rewards, threshold, slope, episodes, window)
