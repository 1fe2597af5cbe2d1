"""What ``skyshield reproduce`` calibrates and evaluates: :class:`EvalConfig` and its presets.

Every name list (samplers, threat models, meta modes, baselines) is checked against its
registry, so an unknown name fails when the config is built, before anything is trained.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

from skyshield.agents.algorithms import BASELINES
from skyshield.attacks.registry import THREAT_MODELS
from skyshield.config import PRESETS, FrozenConfig, check_field_types, field_error
from skyshield.errors import ConfigError
from skyshield.evaluation.campaign import BUILTIN_CAMPAIGNS
from skyshield.meta.registry import EVALUATED_MODES, EVALUATED_SAMPLERS, MODES, SAMPLERS


@dataclass(frozen=True)
class EvalConfig(FrozenConfig):
    """What ``skyshield reproduce`` calibrates and evaluates (paper §5).

    Attributes:
        scenario: evaluation scenario (the paper: the 4-obstacle ``test`` scenario).
        episodes: test episodes per method × attack cell and training seed (100).
        episode_seed: first episode seed; episode ``k`` uses ``episode_seed + k`` (disjoint
            from every training stream, which derive from the training seeds).
        eps: PGD budgets, normalised observation units (0.5 … 2.5).
        pgd_steps: PGD iterations (50).
        gnss: also evaluate the GNSS spoofing cells (constant, drift, zone).
        threat_models: the attacker models every observation attack is flown under:
            ``grey-box`` (through the DDPG surrogate) and/or ``white-box`` (through each
            method's own networks, a meta-policy's acting member).
        samplers: meta-policy samplers evaluated (each in every mode of ``modes``).
        modes: meta-policy modes, ``calibrated`` and/or ``online``.
        switch_every: env steps between meta-policy decisions.
        window: live observations per online shift estimate.
        online_eps, fw_steps: budget and iterations of the online self-induced attack.
        calibration_states: states of the calibration value distributions (1024).
        steps_per_segment: calibration bandit steps per ε (800).
        discount: DTS / D-UCB discount (0.8).
        baselines: baseline agents trained besides the ensemble.
        campaigns: built-in attack campaigns flown by ``reproduce`` (claim C7;
            :mod:`skyshield.evaluation.campaign`), each with ``pgd_steps`` PGD steps.
        campaign_replicas: UAVs flying each campaign side by side (0: the campaign's own).
        campaign_sampler: sampler of the campaigns' adaptive meta-policy.
        shield: also fly every method behind the run-time assurance shield
            (``<method> + shield`` rows; docs/safety.md).
        condition_episodes: calibration flights per arm and condition of the adaptive
            mode's condition table (clean and white-box PGD at each ``eps``; 0: none, the
            adaptive meta-policy then learns from the onboard feedback alone).
    """

    scenario: str = "test"
    episodes: int = 100
    episode_seed: int = 1_000_000
    eps: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5)
    pgd_steps: int = 50
    gnss: bool = True
    threat_models: tuple[str, ...] = tuple(THREAT_MODELS)
    samplers: tuple[str, ...] = EVALUATED_SAMPLERS
    modes: tuple[str, ...] = EVALUATED_MODES
    switch_every: int = 10
    window: int = 32
    online_eps: float = 1.0
    fw_steps: int = 10
    calibration_states: int = 1024
    steps_per_segment: int = 800
    discount: float = 0.8
    baselines: tuple[str, ...] = BASELINES
    campaigns: tuple[str, ...] = BUILTIN_CAMPAIGNS
    campaign_replicas: int = 0
    campaign_sampler: str = "glr-klucb"
    condition_episodes: int = 20
    shield: bool = False

    def __post_init__(self) -> None:
        check_field_types(self)
        for name in (
            "episodes",
            "pgd_steps",
            "switch_every",
            "window",
            "fw_steps",
            "calibration_states",
            "steps_per_segment",
        ):
            if getattr(self, name) < 1:
                field_error(name, "must be ≥ 1", getattr(self, name))
        if self.condition_episodes < 0:
            field_error("condition_episodes", "must be ≥ 0", self.condition_episodes)
        if self.campaign_replicas < 0:
            field_error("campaign_replicas", "must be ≥ 0", self.campaign_replicas)
        if self.campaign_sampler not in SAMPLERS:
            raise ConfigError(
                f"campaign_sampler: unknown sampler {self.campaign_sampler!r} "
                f"(choose from {', '.join(SAMPLERS)})"
            )
        if self.episode_seed < 0:
            field_error("episode_seed", "must be ≥ 0", self.episode_seed)
        if not self.eps or any(e <= 0 for e in self.eps):
            field_error("eps", "must be a non-empty list of budgets > 0", list(self.eps))
        if len(set(self.eps)) != len(self.eps):  # two cells with one key would merge
            field_error("eps", "must name each budget once", list(self.eps))
        if self.online_eps < 0:
            field_error("online_eps", "must be ≥ 0", self.online_eps)
        if not 0 < self.discount <= 1:
            field_error("discount", "must lie in (0, 1]", self.discount)
        for name, (noun, registry) in NAME_LISTS.items():
            _check_names(name, noun, getattr(self, name), registry)


#: The name-list fields: the noun of one name and the registry it comes from.
NAME_LISTS: dict[str, tuple[str, Collection[str]]] = {
    "samplers": ("sampler", SAMPLERS),
    "threat_models": ("threat model", THREAT_MODELS),
    "modes": ("meta-policy mode", MODES),
    "baselines": ("baseline", BASELINES),
    "campaigns": ("campaign", BUILTIN_CAMPAIGNS),
}

#: Name lists that may be empty (no meta-policies, no baselines).
OPTIONAL = ("modes", "baselines", "campaigns")


def _check_names(field: str, noun: str, names: Sequence[str], registry: Collection[str]) -> None:
    """Each of ``names`` once, each a key of ``registry`` (at least one unless optional)."""
    choices = ", ".join(registry)
    if not names and field not in OPTIONAL:
        field_error(field, f"must name at least one {noun} ({choices})", [])
    if len(set(names)) != len(names):
        field_error(field, f"must name each {noun} once", list(names))
    for name in names:
        if name not in registry:
            raise ConfigError(f"{field}: unknown {noun} {name!r} (choose from {choices})")


#: How each training preset's evaluation differs from the paper's (a preset not named here
#: is evaluated as in the paper).
_EVAL_CHANGES: dict[str, dict[str, Any]] = {
    "demo": {
        "episodes": 30,
        "eps": (1.0, 2.0),
        "pgd_steps": 10,
        "samplers": ("dts", "ts", "ucb", "epsilon-greedy"),
        "calibration_states": 256,
        "steps_per_segment": 200,
        "fw_steps": 5,
        "campaigns": ("threat-switch",),
        "campaign_replicas": 5,
        "condition_episodes": 5,
    },
    "smoke": {
        "episodes": 3,
        "eps": (2.0,),
        "pgd_steps": 2,
        "samplers": ("dts", "ts"),
        "modes": ("calibrated", "online"),
        "window": 4,
        "fw_steps": 2,
        "calibration_states": 32,
        "steps_per_segment": 10,
        "switch_every": 20,
        "campaigns": ("clean-pgd-clean",),
        "campaign_replicas": 1,
        "condition_episodes": 1,
    },
}

#: Evaluation settings of each preset of :data:`skyshield.config.PRESETS`.
EVAL_PRESETS: dict[str, EvalConfig] = {
    name: EvalConfig(**_EVAL_CHANGES.get(name, {})) for name in PRESETS
}
