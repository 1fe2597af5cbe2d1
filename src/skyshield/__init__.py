"""SkyShield: secure tactical UAV deconfliction.

Importing the package registers the Gymnasium environment ``skyshield/Deconfliction-v0``.
"""

from importlib.metadata import PackageNotFoundError, version

from skyshield.envs import ENV_ID, register_envs
from skyshield.policies import FixedIFDSPlanner, Policy

try:
    __version__ = version("skyshield")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

register_envs()

__all__ = ["ENV_ID", "FixedIFDSPlanner", "Policy", "__version__"]
