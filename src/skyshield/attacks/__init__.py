"""Attacks: white-box observation attacks, a random baseline, and GNSS spoofing.

See :mod:`skyshield.attacks.base` for the interface and ``examples/custom_attack.py``.
"""

from skyshield.attacks.base import (
    AttackedPolicy,
    ObservationAttack,
    SwitchingPolicy,
    WhiteBoxTarget,
)
from skyshield.attacks.gradient import (
    FGSMAttack,
    FrankWolfeAttack,
    PGDAttack,
    UniformNoiseAttack,
    actor_loss_gradient,
)
from skyshield.attacks.spoofing import GNSSSpoofing

#: Observation attacks by name (``make_attack("pgd", eps=1.0)``).
OBSERVATION_ATTACKS = {cls.name: cls for cls in (FrankWolfeAttack, PGDAttack, FGSMAttack,
                                                 UniformNoiseAttack)}


def make_attack(name: str, eps: float, **kwargs) -> ObservationAttack:
    """An observation attack by name; ConfigError for an unknown name."""
    from skyshield.errors import ConfigError

    if name not in OBSERVATION_ATTACKS:
        raise ConfigError(f"unknown attack {name!r} (choose from "
                          f"{', '.join(OBSERVATION_ATTACKS)}, or a GNSS spoofing cell: "
                          "gnss-constant, gnss-drift, gnss-zone)")
    return OBSERVATION_ATTACKS[name](eps, **kwargs)


__all__ = ["OBSERVATION_ATTACKS", "AttackedPolicy", "FGSMAttack", "FrankWolfeAttack",
           "GNSSSpoofing", "ObservationAttack", "PGDAttack", "SwitchingPolicy",
           "UniformNoiseAttack", "WhiteBoxTarget", "actor_loss_gradient", "make_attack"]
