"""Run-time assurance: a safety monitor and a recovery function behind any policy.

See :mod:`skyshield.safety.shield` and docs/safety.md.
"""

from skyshield.safety.monitor import predict_clearance
from skyshield.safety.shield import ShieldConfig, ShieldedPolicy, default_candidates

__all__ = ["ShieldConfig", "ShieldedPolicy", "default_candidates", "predict_clearance"]
