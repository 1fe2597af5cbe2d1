"""Attacks: white-box observation attacks, a random baseline, and GNSS spoofing.

See :mod:`skyshield.attacks.base` for the interface and ``examples/custom_attack.py``.
"""

from skyshield.attacks.base import (
    AttackedPolicy,
    ObservationAttack,
    PerRowTargets,
    SwitchingPolicy,
)
from skyshield.attacks.gradient import (
    FGSMAttack,
    FrankWolfeAttack,
    PGDAttack,
    UniformNoiseAttack,
    actor_loss_gradient,
)
from skyshield.attacks.spoofing import GNSSSpoofing

#: Observation attacks by name (``make_attack("pgd", eps=1.0)``); channel: the policy's input.
OBSERVATION_ATTACKS = {
    cls.name: cls for cls in (FrankWolfeAttack, PGDAttack, FGSMAttack, UniformNoiseAttack)
}
#: Sensor attacks by name (``make_sensor("gnss-zone", seed=0)``) and their GNSS spoofing mode;
#: channel: the position fix. ``gnss-constant`` is the paper's literal reading (no measurable
#: effect), ``gnss-drift`` cannot be won, ``gnss-zone`` is winnable (see ``spoofing``).
SENSOR_ATTACKS = {"gnss-constant": "constant", "gnss-drift": "drift", "gnss-zone": "zone"}


def attack_channel(name: str) -> str:
    """``none``, ``observation`` or ``position``: what an attack by that name perturbs."""
    if name == "none":
        return "none"
    return "position" if name in SENSOR_ATTACKS else "observation"


def make_sensor(name: str, seed: int = 0) -> GNSSSpoofing:
    """A sensor attack by name; ConfigError for an unknown name."""
    from skyshield.errors import ConfigError

    if name not in SENSOR_ATTACKS:
        raise ConfigError(
            f"unknown sensor attack {name!r} (choose from {', '.join(SENSOR_ATTACKS)})"
        )
    return GNSSSpoofing(SENSOR_ATTACKS[name], seed=seed)


def make_attack(name: str, eps: float, **kwargs) -> ObservationAttack:
    """An observation attack by name; ConfigError for an unknown name."""
    from skyshield.errors import ConfigError

    if name not in OBSERVATION_ATTACKS:
        raise ConfigError(
            f"unknown attack {name!r} (choose from "
            f"{', '.join(OBSERVATION_ATTACKS)}, or a GNSS spoofing cell: "
            "gnss-constant, gnss-drift, gnss-zone)"
        )
    return OBSERVATION_ATTACKS[name](eps, **kwargs)


__all__ = [
    "OBSERVATION_ATTACKS",
    "SENSOR_ATTACKS",
    "AttackedPolicy",
    "FGSMAttack",
    "FrankWolfeAttack",
    "GNSSSpoofing",
    "ObservationAttack",
    "PGDAttack",
    "PerRowTargets",
    "SwitchingPolicy",
    "UniformNoiseAttack",
    "actor_loss_gradient",
    "attack_channel",
    "make_attack",
    "make_sensor",
]
