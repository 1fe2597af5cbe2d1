"""Attacks: white-box observation attacks, a random baseline, and GNSS spoofing.

See :mod:`skyshield.attacks.base` for the interface, :mod:`skyshield.attacks.registry` for
the names, and ``examples/custom_attack.py``.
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
from skyshield.attacks.registry import (
    ATTACK_NAMES,
    OBSERVATION_ATTACKS,
    SENSOR_ATTACKS,
    SURVEILLANCE_ATTACKS,
    THREAT_MODELS,
    attack_channel,
    check_attack_name,
    check_threat_model,
    make_attack,
    make_sensor,
    make_surveillance_attack,
)
from skyshield.attacks.spoofing import GNSSSpoofing
from skyshield.attacks.surveillance import GhostIntruder, OffsetIntruder, VelocitySpoof

__all__ = [
    "ATTACK_NAMES",
    "OBSERVATION_ATTACKS",
    "SENSOR_ATTACKS",
    "SURVEILLANCE_ATTACKS",
    "THREAT_MODELS",
    "AttackedPolicy",
    "FGSMAttack",
    "FrankWolfeAttack",
    "GNSSSpoofing",
    "GhostIntruder",
    "ObservationAttack",
    "OffsetIntruder",
    "PGDAttack",
    "PerRowTargets",
    "SwitchingPolicy",
    "UniformNoiseAttack",
    "VelocitySpoof",
    "actor_loss_gradient",
    "attack_channel",
    "check_attack_name",
    "check_threat_model",
    "make_attack",
    "make_sensor",
    "make_surveillance_attack",
]
