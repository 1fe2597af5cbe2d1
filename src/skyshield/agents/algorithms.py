"""The registry of agents: every algorithm is a set of switches on one off-policy core.

=============  =====  ==========  ===========  ==============  =========  ===========
name           α      acting      critic       SGLD + β avg.   adversary  observations
=============  =====  ==========  ===========  ==============  =========  ===========
``ddpg``       0      μ           mixed (=μ)   no              —          true
``ar-ddpg``    (0,1)  mixed D5    mixed D6     yes (D4–D12)    every step true
``nr-mdp``     (0,1)  mixed       mixed        no              1 / 10     true
``pr-mdp``     (0,1)  ν w.p. α    expected     no              1 / 10     true
``adv-ddpg``   0      μ           mixed (=μ)   no              —          FGSM ε
=============  =====  ==========  ===========  ==============  =========  ===========

*mixed*: ``(1−α)μ + αν``; *expected* (PR-MDP): ``(1−α)Q'(s', μ') + αQ'(s', ν')``
(Tessler et al. 2019). docs/agents.md lists the reference code's slips avoided here (the
actor losses use the true state ``s``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from skyshield.errors import ConfigError


@dataclass(frozen=True)
class Algorithm:
    """The switches that make an algorithm out of the shared core.

    ``label`` names it in tables and figures; ``baseline`` makes it one of the comparison
    agents ``skyshield reproduce`` trains beside the ensemble (:data:`BASELINES`).
    """

    name: str
    label: str
    description: str
    uses_alpha: bool
    default_alpha: float | None
    baseline: bool = False
    probabilistic: bool = False  # PR-MDP acting and critic target
    langevin: bool = False  # SGLD noise (ψ) and parameter averaging (β)
    periodic_adversary: bool = False  # one adversary step per `adversary_every` actor steps
    adversarial_observations: bool = False  # AdvDDPG


#: Every algorithm by name. Adding one that is a combination of the core's switches is one
#: entry here (docs/architecture.md); the CLI's ``--algo`` and the configs read this table.
ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("ddpg", "DDPG", "DDPG (Lillicrap et al. 2016), the nominal policy", False, None),
        Algorithm(
            "ar-ddpg",
            "AR-DDPG",
            "action-robust DDPG with SGLD mixed-Nash training (Algorithm 1)",
            True,
            None,
            langevin=True,
        ),
        Algorithm(
            "pr-mdp",
            "PR-MDP",
            "probabilistic-robust MDP (Tessler et al. 2019)",
            True,
            0.1,
            baseline=True,
            probabilistic=True,
            periodic_adversary=True,
        ),
        Algorithm(
            "nr-mdp",
            "NR-MDP",
            "noisy-robust MDP (Tessler et al. 2019)",
            True,
            0.1,
            baseline=True,
            periodic_adversary=True,
        ),
        Algorithm(
            "adv-ddpg",
            "AdvDDPG",
            "DDPG trained on FGSM-perturbed observations (Pattanaik et al. 2018)",
            False,
            None,
            baseline=True,
            adversarial_observations=True,
        ),
    )
}

#: The comparison agents (paper §5): PR-MDP, NR-MDP, AdvDDPG.
BASELINES: tuple[str, ...] = tuple(name for name, a in ALGORITHMS.items() if a.baseline)


@dataclass(frozen=True)
class MemberSpec:
    """One agent to train: its algorithm, α and seed; ``name`` labels it in logs and files."""

    algorithm: str
    alpha: float
    seed: int
    name: str

    @property
    def info(self) -> Algorithm:
        return ALGORITHMS[self.algorithm]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def make_spec(
    algorithm: str, seed: int, alpha: float | None = None, name: str | None = None
) -> MemberSpec:
    """A validated :class:`MemberSpec`; ``alpha`` defaults per algorithm (ConfigError if bad)."""
    if algorithm not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {algorithm!r} (choose from {', '.join(ALGORITHMS)})")
    info = ALGORITHMS[algorithm]
    if not info.uses_alpha:
        if alpha not in (None, 0, 0.0):
            raise ConfigError(f"{algorithm} has no adversary; --alpha must be omitted or 0")
        alpha = 0.0
    else:
        alpha = info.default_alpha if alpha is None else alpha
        if alpha is None:
            raise ConfigError(f"{algorithm} needs --alpha in (0, 1)")
        if not (math.isfinite(alpha) and 0.0 < alpha < 1.0):
            raise ConfigError(f"alpha must lie in (0, 1) for {algorithm}, got {alpha}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    if name is None:
        name = algorithm if not info.uses_alpha else f"{algorithm}-alpha{alpha:g}"
    return MemberSpec(algorithm, float(alpha), int(seed), name)
