"""Summary statistics: means with 95% bootstrap confidence intervals per evaluation cell."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import bootstrap

#: Per-episode metrics summarised (booleans become rates).
METRICS = ("total_reward", "conflicts", "steps_in_conflict", "conflict_free",
           "min_separation", "reached_goal", "path_length", "steps")
CELL = ("method", "attack", "eps")


def bootstrap_ci(values: Sequence[float], confidence: float = 0.95, resamples: int = 2000,
                 seed: int = 0) -> tuple[float, float, float]:
    """``(mean, low, high)``: percentile bootstrap of the mean (``scipy.stats.bootstrap``).

    With fewer than two values, or all values equal, the interval collapses to the mean.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return (float("nan"),) * 3
    mean = float(x.mean())
    if x.size < 2 or np.ptp(x) == 0.0:
        return mean, mean, mean
    ci = bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=resamples,
                   method="percentile", vectorized=True,
                   random_state=np.random.default_rng(seed)).confidence_interval
    return mean, float(ci.low), float(ci.high)


def summarize(rows: Sequence[dict[str, Any]], metrics: Sequence[str] = METRICS,
              seed: int = 0) -> list[dict[str, Any]]:
    """One row per (method, attack, eps): ``n`` and ``<metric>_mean/_low/_high``.

    Episodes of every training seed are pooled; the bootstrap resamples episodes.
    """
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in CELL), []).append(row)
    out = []
    for key, members in groups.items():
        summary: dict[str, Any] = dict(zip(CELL, key, strict=True))
        summary["n"] = len(members)
        summary["training_seeds"] = len({r["training_seed"] for r in members})
        for metric in metrics:
            mean, low, high = bootstrap_ci([float(r[metric]) for r in members], seed=seed)
            summary[f"{metric}_mean"], summary[f"{metric}_low"], summary[f"{metric}_high"] = \
                mean, low, high
        out.append(summary)
    return out


def summary_fields(metrics: Sequence[str] = METRICS) -> list[str]:
    return [*CELL, "n", "training_seeds",
            *(f"{m}_{s}" for m in metrics for s in ("mean", "low", "high"))]
