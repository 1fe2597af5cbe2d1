"""The meta-policy: value-distribution shifts, bandit samplers, calibration, switching.

See ``docs/meta-policy.md``.
"""

from skyshield.meta.calibration import CalibrationResult, calibrate, collect_states, run_bandit
from skyshield.meta.policy import MetaPolicy, build_meta_policy, load_policy
from skyshield.meta.registry import MODES, SAMPLERS, make_sampler, sampler_from_state
from skyshield.meta.samplers import Sampler
from skyshield.meta.shift import (
    self_induced_shift,
    true_probabilities,
    value_shifts,
    wasserstein_1,
)

__all__ = [
    "MODES",
    "SAMPLERS",
    "CalibrationResult",
    "MetaPolicy",
    "Sampler",
    "build_meta_policy",
    "calibrate",
    "collect_states",
    "load_policy",
    "make_sampler",
    "run_bandit",
    "sampler_from_state",
    "self_induced_shift",
    "true_probabilities",
    "value_shifts",
    "wasserstein_1",
]
