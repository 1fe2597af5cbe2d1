"""Evaluation: methods × attacks × ε × threat model, every method on the same seeded episodes.

``evaluate(methods, attacks, seeds)`` flies every method under every attack on the episodes
``seeds`` (batched: all episodes of a cell in one rollout) and returns one row per episode::

    method, attack, eps, threat_model, training_seed, episode, seed, total_reward, conflicts,
    steps_in_conflict, conflict_free, min_separation, reached_goal, path_length, steps

Attacks are named: ``none``; the observation attacks of :mod:`skyshield.attacks` (``pgd``,
``fgsm``, ``frank-wolfe``, ``uniform``) at a budget ε; the GNSS spoofing cells of
:data:`~skyshield.attacks.SENSOR_ATTACKS` (ε unused, 0 in the table); or any
:class:`~skyshield.attacks.ObservationAttack` instance (a user attack).

**Threat models** (docs/evaluation.md; column ``threat_model``). Observation attacks are flown once
per threat model in ``threat_models``:

* ``grey-box`` (the paper's Appendix F): every method, single agents included, is attacked
  through one common surrogate, the DDPG reference (``surrogate``);
* ``white-box``: every method is attacked through its own networks; a switching meta-policy
  through the member that acts at that step (an attacker who knows the switcher's choice,
  :meth:`~skyshield.meta.MetaPolicy.next_arms`). A policy with no networks and no members
  (the fixed planner) ignores its observation, so no observation attack can move it.

Clean cells have ``threat_model = none`` and GNSS cells ``sensor`` (a black-box attack on the
position fix, the same for every method).

**Pairing.** Every method sees the same episodes (``seeds``), and every attack of a cell is
built with the same seed (``attack_seed + cell``), so differences between methods are paired
episode by episode. The observation-attack flights of one threat model fly side by side in
one batch (:class:`~skyshield.policies.PolicyBlocks`) under one attack instance, whose
batched gradient passes cost per call rather than per row; each row is still attacked through
the networks its threat model names (the surrogate, or the method's own / acting member).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.attacks import (
    OBSERVATION_ATTACKS,
    SENSOR_ATTACKS,
    THREAT_MODELS,
    AttackedPolicy,
    ObservationAttack,
    SwitchingPolicy,
    attack_channel,
    check_attack_name,
    check_threat_model,
    make_sensor,
)
from skyshield.envs.simulator import NavigationSensor
from skyshield.errors import ConfigError
from skyshield.evaluation.methods import SHIELD_SUFFIX
from skyshield.io import atomic_write_csv
from skyshield.policies import Differentiable, Policy, PolicyBlocks, policy_hooks
from skyshield.rollout import EPISODE_FIELDS, rollout

ROW_FIELDS = (
    "method",
    "attack",
    "eps",
    "threat_model",
    "training_seed",
    "episode",
    *EPISODE_FIELDS,
    "interventions",
    "intervention_rate",
)


@dataclass(frozen=True)
class AttackSpec:
    """A named attack at a budget (``attack`` may be a user ObservationAttack instance).

    ``params`` are extra keyword arguments of a named observation attack (e.g. PGD's
    ``steps``). :meth:`build` makes a fresh instance from the cell's seed. Where a cell's
    methods fly alone (GNSS cells, the DDPG surrogate) each gets the same draws; where they
    fly side by side under one instance (:func:`evaluate`'s observation-attack batches),
    PGD's random starts are drawn once for the batch, so they depend on which methods share
    it.
    """

    attack: str | ObservationAttack
    eps: float = 0.0
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.attack if isinstance(self.attack, str) else self.attack.name

    @property
    def channel(self) -> str:
        """``none``, ``observation`` (the policy's input) or ``position`` (the GNSS fix)."""
        return attack_channel(self.name)

    def validate(self) -> AttackSpec:
        if isinstance(self.attack, str):
            check_attack_name(self.attack)
        if not (np.isfinite(self.eps) and self.eps >= 0):
            raise ConfigError(f"attack budget eps must be a finite number ≥ 0, got {self.eps}")
        return self

    def build(self, seed: int) -> ObservationAttack:
        """A fresh observation attack seeded with ``seed`` (a user instance is deep-copied,
        its generators as they are)."""
        if isinstance(self.attack, ObservationAttack):
            return copy.deepcopy(self.attack)
        return OBSERVATION_ATTACKS[self.attack](self.eps, seed=seed, **dict(self.params))

    def sensor(self, seed: int) -> NavigationSensor:
        return make_sensor(self.name, seed)


def standard_attacks(
    eps_values: Sequence[float] = (0.5, 1.0, 1.5, 2.0, 2.5), gnss: bool = True, pgd_steps: int = 50
) -> list[AttackSpec]:
    """The paper's grid: no attack, PGD at each ε, and the GNSS spoofing cells."""
    specs = [
        AttackSpec("none"),
        *(AttackSpec("pgd", float(e), {"steps": int(pgd_steps)}) for e in eps_values),
    ]
    return specs + ([AttackSpec(a) for a in SENSOR_ATTACKS] if gnss else [])


def cell_threat_models(spec: AttackSpec, threat_models: Sequence[str]) -> list[str]:
    """The threat models a cell is flown under: each of ``threat_models`` for an
    observation attack, ``none`` for the clean cell, ``sensor`` for GNSS spoofing."""
    if spec.channel == "none":
        return ["none"]
    if spec.channel == "position":
        return ["sensor"]
    return list(threat_models)


def attacked_policy(
    policy: Policy, attack: ObservationAttack, threat_model: str, surrogate: Differentiable | None
) -> AttackedPolicy:
    """``policy`` under ``attack`` as ``threat_model`` defines the attacker's gradients."""
    check_threat_model(threat_model)
    if threat_model == "grey-box" and attack.white_box:
        if surrogate is None:
            raise ConfigError("the grey-box threat model needs a surrogate (the DDPG reference)")
        return AttackedPolicy(policy, attack, target=surrogate)
    return AttackedPolicy(policy, attack)  # white-box: its own networks or acting member


def evaluate(
    methods: Mapping[str, Policy],
    attacks: Sequence[AttackSpec],
    seeds: Sequence[int],
    *,
    scenario: str = "test",
    surrogate: Differentiable | None = None,
    threat_models: Sequence[str] = tuple(THREAT_MODELS),
    training_seed: int = 0,
    attack_seed: int = 0,
    shield: Any = None,
    track_check: Any = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """One row per method × attack × threat model × episode (see the module docstring);
    ``progress``: a progress bar over the attack cells.

    With a ``shield`` (a :class:`~skyshield.safety.ShieldConfig`) every method is also flown
    behind the run-time assurance shield — outside the attack, which still perturbs the
    method's observation only — as ``<method> + shield``, on the same episodes and attack
    draws; ``interventions`` counts the steps the shield flew another action than the
    method's (0 unshielded), ``intervention_rate`` their share of the episode's steps. A
    ``track_check`` (:class:`~skyshield.safety.plausibility.TrackPlausibility`) screens the
    intruder reports of every flight, shielded or not (the navigation stack, not the shield).
    """
    seeds = [int(s) for s in seeds]
    specs = [a.validate() for a in attacks]
    for tm in threat_models:
        check_threat_model(tm)
    rows: list[dict[str, Any]] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(specs), unit="cell", desc="evaluate", leave=False, disable=None)
    for cell, spec in enumerate(specs):
        if bar is not None:
            bar.set_postfix_str(spec.name + (f" ε {spec.eps:g}" if spec.eps else ""))
        seed = attack_seed + cell
        eps = float(spec.eps) if spec.channel == "observation" else 0.0
        tms = cell_threat_models(spec, threat_models)
        configs = (None, shield) if shield is not None else (None,)
        # The cell's distinct flights: identical attacker and policy are flown once.
        flights: dict[tuple, tuple] = {}
        for tm in tms:
            for policy in methods.values():
                for config in configs:
                    key = (id(policy), _gradient_source(policy, tm, surrogate), config is not None)
                    flights.setdefault(key, (policy, tm, config))
        flown = _fly_cell(flights, spec, surrogate, seed, scenario, seeds, track_check)
        for tm in tms:
            for method, policy in methods.items():
                for config in configs:
                    key = (id(policy), _gradient_source(policy, tm, surrogate), config is not None)
                    episodes, interventions = flown[key]
                    label = method + (SHIELD_SUFFIX if config is not None else "")
                    rows += [
                        {
                            "method": label,
                            "attack": spec.name,
                            "eps": eps,
                            "threat_model": tm,
                            "training_seed": int(training_seed),
                            "episode": k,
                            **ep.as_row(),
                            "interventions": int(interventions[k]),
                            "intervention_rate": int(interventions[k]) / max(ep.steps, 1),
                        }
                        for k, ep in enumerate(episodes)
                    ]
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return rows


def _fly_cell(flights, spec, surrogate, seed, scenario, seeds, track_check):
    """Every flight of one cell: ``key → (episodes, interventions)``. The observation-attack
    flights of one threat model without a shield fly side by side (:class:`PolicyBlocks`),
    under one batched attack; the others alone."""
    flown: dict[tuple, tuple] = {}
    together: dict[str, list[tuple]] = {}
    for key, (policy, tm, config) in flights.items():
        # The surrogate itself flies alone: its grey-box and white-box flights are the same
        # (one attacker, one policy) whichever job of the cell flies them.
        shared = policy is not surrogate and _flies_side_by_side(policy, tm)
        if config is None and tm in THREAT_MODELS and shared:
            together.setdefault(tm, []).append((key, policy))
        else:
            flown[key] = _fly(
                policy, spec, tm, surrogate, seed, scenario, seeds, config, track_check
            )
    for tm, group in together.items():
        if len(group) == 1:
            ((key, policy),) = group
            flown[key] = _fly(policy, spec, tm, surrogate, seed, scenario, seeds, None, track_check)
            continue
        blocks = PolicyBlocks([policy for _, policy in group], len(seeds))
        every = _fly(
            blocks, spec, tm, surrogate, seed, scenario, list(seeds) * len(group), None, track_check
        )[0]
        for (key, _), episodes in zip(group, blocks.split(every), strict=True):
            flown[key] = (episodes, np.zeros(len(episodes), dtype=np.int64))
    return flown


def _flies_side_by_side(policy, threat_model: str) -> bool:
    """Whether ``policy`` can share a batched attack under ``threat_model``: not one that
    ignores its observation (no attack reaches it) or reads the navigation data, and under
    the white-box model one with networks or members to differentiate through."""
    if getattr(policy, "ignores_observation", False) or policy_hooks(policy).navigate is not None:
        return False
    if threat_model == "grey-box":
        return True
    return isinstance(policy, Differentiable) or isinstance(policy, SwitchingPolicy)


def _gradient_source(policy, threat_model: str, surrogate) -> Any:
    """What the attacker differentiates through: two cells with the same policy and source
    fly the same episodes (DDPG is its own grey-box surrogate; the planner ignores its
    observation under every threat model)."""
    if threat_model in ("none", "sensor"):
        return threat_model
    if getattr(policy, "ignores_observation", False):
        return "ignores observation"
    return id(surrogate) if threat_model == "grey-box" else id(policy)


def _fly(
    policy,
    spec: AttackSpec,
    threat_model: str,
    surrogate,
    seed: int,
    scenario,
    seeds,
    shield,
    track_check=None,
):
    """The episodes of one cell and the shield's interventions per episode (zeros without)."""
    sensor = spec.sensor(seed) if threat_model == "sensor" else None
    flown = policy
    if threat_model not in ("none", "sensor"):
        flown = attacked_policy(policy, spec.build(seed), threat_model, surrogate)
    if shield is not None:
        from skyshield.safety import ShieldedPolicy

        flown = ShieldedPolicy(flown, shield)
    episodes = rollout(flown, scenario, seeds, sensor=sensor, track_check=track_check)[0]
    if shield is None:
        return episodes, np.zeros(len(episodes), dtype=np.int64)
    return episodes, flown.episode_stats()["interventions"]


def add_best_in_hindsight(
    rows: list[dict[str, Any]], candidates: Sequence[str], label: str = "best member (hindsight)"
) -> list[dict[str, Any]]:
    """Per attack cell, threat model and training seed, copy the rows of the candidate with
    the highest mean reward under the label: an upper reference for switching (it knows the
    attack's outcome in advance)."""
    extra = []
    key = ("attack", "eps", "threat_model", "training_seed")
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k, "") for k in key), []).append(r)
    for cell in sorted(groups, key=str):
        mine = groups[cell]
        scores = {
            c: np.mean([r["total_reward"] for r in mine if r["method"] == c])
            for c in candidates
            if any(r["method"] == c for r in mine)
        }
        if not scores:
            continue
        best = max(scores, key=scores.__getitem__)
        extra += [{**r, "method": label} for r in mine if r["method"] == best]
    return rows + extra


def write_results(rows: list[dict[str, Any]], out: Path) -> list[str]:
    """episodes.csv (with the best-member-in-hindsight rows) and summary.csv."""
    from skyshield.evaluation.methods import hindsight_candidates
    from skyshield.evaluation.stats import summarize, summary_fields

    rows = add_best_in_hindsight(rows, hindsight_candidates([r["method"] for r in rows]))
    out = Path(out)
    episodes = atomic_write_csv(out / "results" / "episodes.csv", rows, ROW_FIELDS)
    summary = atomic_write_csv(out / "results" / "summary.csv", summarize(rows), summary_fields())
    return [str(episodes), str(summary)]
