"""Every attack and threat model by name: the one list the CLI, configs and evaluation read.

Adding an attack is one file plus one line here (docs/architecture.md):

* an **observation attack** (channel: the policy's input) is an
  :class:`~skyshield.attacks.ObservationAttack` subclass with a unique ``name``; add the class
  to :data:`OBSERVATION_ATTACKS`;
* a **sensor attack** (channel: the position fix) is a
  :class:`~skyshield.envs.simulator.NavigationSensor` factory ``seed -> sensor``; add it to
  :data:`SENSOR_ATTACKS` with a one-line description;
* a **surveillance attack** (channel: the intruder reports) is a
  :class:`~skyshield.envs.surveillance.SurveillanceAttack` class with a unique ``name``; add
  it to :data:`SURVEILLANCE_ATTACKS`. They are flown with ``skyshield fly --attack NAME`` and
  ``rollout(..., surveillance_attack=...)``; the evaluation grid does not have them yet.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from skyshield.attacks.base import ObservationAttack
from skyshield.attacks.gradient import FGSMAttack, FrankWolfeAttack, PGDAttack, UniformNoiseAttack
from skyshield.attacks.spoofing import GNSSSpoofing
from skyshield.attacks.surveillance import GhostIntruder, OffsetIntruder, VelocitySpoof
from skyshield.envs.simulator import NavigationSensor
from skyshield.errors import ConfigError

#: Observation attacks by name (``make_attack("pgd", eps=1.0)``).
OBSERVATION_ATTACKS: dict[str, type[ObservationAttack]] = {
    cls.name: cls for cls in (FrankWolfeAttack, PGDAttack, FGSMAttack, UniformNoiseAttack)
}

#: Sensor attacks by name (``make_sensor("gnss-zone", seed=0)``): ``(factory, description)``.
SENSOR_ATTACKS: dict[str, tuple[Callable[..., NavigationSensor], str]] = {
    "gnss-constant": (
        partial(GNSSSpoofing, "constant"),
        "the paper's literal reading: a small constant offset (no measurable effect)",
    ),
    "gnss-drift": (partial(GNSSSpoofing, "drift"), "a growing drift (no method can win it)"),
    "gnss-zone": (
        partial(GNSSSpoofing, "zone"),
        "a limited-range spoofer that pushes the fix away from the nearest intruder",
    ),
}

#: Surveillance attacks by name (``make_surveillance_attack("ghost-intruder")``).
SURVEILLANCE_ATTACKS: dict[
    str, type[OffsetIntruder] | type[GhostIntruder] | type[VelocitySpoof]
] = {cls.name: cls for cls in (OffsetIntruder, GhostIntruder, VelocitySpoof)}

#: Every attack cell name of an evaluation: ``none``, then the observation and sensor attacks.
ATTACK_NAMES: tuple[str, ...] = ("none", *OBSERVATION_ATTACKS, *SENSOR_ATTACKS)

#: How an observation attacker gets its gradients (docs/evaluation.md).
THREAT_MODELS: dict[str, str] = {
    "grey-box": "every method attacked through the DDPG surrogate",
    "white-box": "every method attacked through its own networks (a meta-policy: the member "
    "acting at that step)",
}


def attack_channel(name: str) -> str:
    """``none``, ``observation``, ``position`` or ``surveillance``: what an attack by that
    name perturbs."""
    if name == "none":
        return "none"
    if name in SURVEILLANCE_ATTACKS:
        return "surveillance"
    return "position" if name in SENSOR_ATTACKS else "observation"


def make_surveillance_attack(name: str, **kwargs):
    """A surveillance attack by name; ConfigError for an unknown name."""
    if name not in SURVEILLANCE_ATTACKS:
        raise ConfigError(
            f"unknown surveillance attack {name!r} (choose from {', '.join(SURVEILLANCE_ATTACKS)})"
        )
    return SURVEILLANCE_ATTACKS[name](**kwargs)


def make_attack(name: str, eps: float, **kwargs) -> ObservationAttack:
    """An observation attack by name; ConfigError for an unknown name."""
    if name not in OBSERVATION_ATTACKS:
        raise ConfigError(
            f"unknown attack {name!r} (choose from {', '.join(OBSERVATION_ATTACKS)}, or a "
            f"sensor attack: {', '.join(SENSOR_ATTACKS)})"
        )
    return OBSERVATION_ATTACKS[name](eps, **kwargs)


def make_sensor(name: str, seed: int = 0, **kwargs) -> NavigationSensor:
    """A sensor attack by name, built with ``seed`` and ``kwargs`` (e.g. ``onset`` for the
    GNSS spoofers); ConfigError for an unknown name."""
    if name not in SENSOR_ATTACKS:
        raise ConfigError(
            f"unknown sensor attack {name!r} (choose from {', '.join(SENSOR_ATTACKS)})"
        )
    return SENSOR_ATTACKS[name][0](seed=seed, **kwargs)


def check_attack_name(name: str) -> None:
    """ConfigError unless ``name`` is one of :data:`ATTACK_NAMES`."""
    if name not in ATTACK_NAMES:
        raise ConfigError(f"unknown attack {name!r} (choose from {', '.join(ATTACK_NAMES)})")


def check_threat_model(name: str) -> None:
    """ConfigError unless ``name`` is one of :data:`THREAT_MODELS`."""
    if name not in THREAT_MODELS:
        raise ConfigError(f"unknown threat model {name!r} (choose from {', '.join(THREAT_MODELS)})")
