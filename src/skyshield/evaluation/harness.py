"""Evaluation: methods × attacks × ε, every method on the same seeded episodes, one tidy table.

``evaluate(methods, attacks, seeds)`` flies every method under every attack on the episodes
``seeds`` (batched: all episodes of a cell in one rollout) and returns one row per episode::

    method, attack, eps, training_seed, episode, seed, total_reward, conflicts,
    steps_in_conflict, conflict_free, min_separation, reached_goal, path_length, steps

Attacks are named: ``none``; the observation attacks of :mod:`skyshield.attacks` (``pgd``,
``fgsm``, ``frank-wolfe``, ``uniform``) at a budget ε; ``gnss-constant`` and ``gnss-drift``
(ε unused, 0 in the table); or any :class:`~skyshield.attacks.ObservationAttack` instance
(a user attack). White-box attacks on a method without gradients (the planner, the
meta-policy) use the ``surrogate`` (the DDPG reference, the paper's grey-box threat).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from skyshield.attacks import (
    OBSERVATION_ATTACKS,
    AttackedPolicy,
    GNSSSpoofing,
    ObservationAttack,
    WhiteBoxTarget,
)
from skyshield.errors import ConfigError
from skyshield.evaluation.rollout import EPISODE_FIELDS, rollout
from skyshield.policies import Policy

SENSOR_ATTACKS = ("gnss-constant", "gnss-drift")
ATTACK_NAMES = ("none", *OBSERVATION_ATTACKS, *SENSOR_ATTACKS)
ROW_FIELDS = ("method", "attack", "eps", "training_seed", "episode", *EPISODE_FIELDS)


@dataclass(frozen=True)
class AttackSpec:
    """A named attack at a budget (``attack`` may be a user ObservationAttack instance)."""

    attack: str | ObservationAttack
    eps: float = 0.0

    @property
    def name(self) -> str:
        return self.attack if isinstance(self.attack, str) else self.attack.name

    def validate(self) -> AttackSpec:
        if isinstance(self.attack, str) and self.attack not in ATTACK_NAMES:
            raise ConfigError(f"unknown attack {self.attack!r} (choose from "
                              f"{', '.join(ATTACK_NAMES)})")
        if not (np.isfinite(self.eps) and self.eps >= 0):
            raise ConfigError(f"attack budget eps must be a finite number ≥ 0, got {self.eps}")
        return self


def standard_attacks(eps_values: Sequence[float] = (0.5, 1.0, 1.5, 2.0, 2.5),
                     gnss: bool = True) -> list[AttackSpec]:
    """The paper's grid: no attack, PGD at each ε, both GNSS spoofing variants."""
    specs = [AttackSpec("none"), *(AttackSpec("pgd", float(e)) for e in eps_values)]
    return specs + ([AttackSpec(a) for a in SENSOR_ATTACKS] if gnss else [])


def _attacked(policy: Policy, spec: AttackSpec, surrogate: WhiteBoxTarget | None,
              seed: int):
    """``(policy to fly, sensor)`` for one attack cell."""
    if spec.name == "none":
        return policy, None
    if isinstance(spec.attack, str) and spec.attack in SENSOR_ATTACKS:
        return policy, GNSSSpoofing(spec.attack.split("-")[1], seed=seed)
    attack = (OBSERVATION_ATTACKS[spec.attack](spec.eps, seed=seed)
              if isinstance(spec.attack, str) else spec.attack)
    target = None
    if attack.white_box:
        target = policy if isinstance(policy, WhiteBoxTarget) else surrogate
        if target is None:
            raise ConfigError(f"{attack!r} needs gradients: give a surrogate for {policy!r}")
    return AttackedPolicy(policy, attack, target=target), None


def evaluate(methods: Mapping[str, Policy], attacks: Sequence[AttackSpec], seeds: Sequence[int],
             *, scenario: str = "test", surrogate: WhiteBoxTarget | None = None,
             training_seed: int = 0, attack_seed: int = 0) -> list[dict[str, Any]]:
    """One row per method × attack × episode (see the module docstring).

    Every method sees the same episodes (``seeds``) and, per attack cell, an attack with the
    same seed, so differences between methods are paired.
    """
    seeds = [int(s) for s in seeds]
    specs = [a.validate() for a in attacks]
    rows: list[dict[str, Any]] = []
    for cell, spec in enumerate(specs):
        for method, policy in methods.items():
            flown, sensor = _attacked(policy, spec, surrogate, attack_seed + cell)
            episodes, _ = rollout(flown, scenario, seeds, sensor=sensor)
            eps = 0.0 if spec.name in ("none", *SENSOR_ATTACKS) else float(spec.eps)
            for k, ep in enumerate(episodes):
                rows.append({"method": method, "attack": spec.name, "eps": eps,
                             "training_seed": int(training_seed), "episode": k,
                             **ep.as_row()})
    return rows


def add_best_in_hindsight(rows: list[dict[str, Any]], candidates: Sequence[str],
                          label: str = "best member (hindsight)") -> list[dict[str, Any]]:
    """Per attack cell and training seed, copy the rows of the candidate with the highest
    mean reward under the label: an honest upper reference for switching (it knows the
    attack's outcome in advance)."""
    extra = []
    cells = {(r["attack"], r["eps"], r["training_seed"]) for r in rows}
    for cell in sorted(cells, key=str):
        mine = [r for r in rows if (r["attack"], r["eps"], r["training_seed"]) == cell]
        scores = {c: np.mean([r["total_reward"] for r in mine if r["method"] == c])
                  for c in candidates if any(r["method"] == c for r in mine)}
        if not scores:
            continue
        best = max(scores, key=scores.get)
        extra += [{**r, "method": label} for r in mine if r["method"] == best]
    return rows + extra
