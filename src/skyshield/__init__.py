"""SkyShield: secure tactical UAV deconfliction.

Importing the package registers the Gymnasium environment ``skyshield/Deconfliction-v0``
(the env's code is imported when an env is made). The names below are imported when first
used, so ``import skyshield`` stays light (no PyTorch, no Numba).
"""

import sys
import types
from typing import Any

from skyshield._lazy import lazy_exports
from skyshield.envs import ENV_ID, register_envs


class _Package(types.ModuleType):
    """The package module: ``skyshield.rollout`` stays the function (as ``from skyshield
    import rollout`` gives it) when the submodule of the same name is imported, which would
    otherwise set the package's attribute to the module."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "rollout" and isinstance(value, types.ModuleType):
            value = value.rollout
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package

register_envs()

_EXPORTS = {
    "__version__": "skyshield._version",
    "DifferentiablePolicy": "skyshield.policies",
    "FixedIFDSPlanner": "skyshield.policies",
    "Policy": "skyshield.policies",
    "rollout": "skyshield.rollout",
}


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

__all__ = [
    "ENV_ID",
    "DifferentiablePolicy",
    "FixedIFDSPlanner",
    "Policy",
    "__version__",
    "rollout",
]
