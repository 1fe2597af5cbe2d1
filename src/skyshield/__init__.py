"""SkyShield: secure tactical UAV deconfliction.

Importing the package registers the Gymnasium environment ``skyshield/Deconfliction-v0``.
"""

from skyshield._version import __version__
from skyshield.envs import ENV_ID, register_envs
from skyshield.policies import DifferentiablePolicy, FixedIFDSPlanner, Policy
from skyshield.rollout import rollout

register_envs()

__all__ = [
    "ENV_ID",
    "DifferentiablePolicy",
    "FixedIFDSPlanner",
    "Policy",
    "__version__",
    "rollout",
]
