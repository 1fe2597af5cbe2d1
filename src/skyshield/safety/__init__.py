"""Run-time assurance: a safety monitor and a recovery function behind any policy.

See :mod:`skyshield.safety.shield` and docs/safety.md.
"""

from skyshield.safety.monitor import (
    Forecast,
    HarmonicTracker,
    PicturePredictor,
    ReportTracker,
    WindEstimator,
    extrapolate,
    predict_clearance,
    predict_goal_distance,
)
from skyshield.safety.shield import (
    ShieldConfig,
    ShieldedPolicy,
    grid_candidates,
    planner_candidate,
    recovery_grid,
)

__all__ = [
    "Forecast",
    "HarmonicTracker",
    "PicturePredictor",
    "ReportTracker",
    "ShieldConfig",
    "ShieldedPolicy",
    "WindEstimator",
    "extrapolate",
    "grid_candidates",
    "planner_candidate",
    "predict_clearance",
    "predict_goal_distance",
    "recovery_grid",
]
