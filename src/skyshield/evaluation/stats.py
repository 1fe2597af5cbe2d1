"""Summary statistics: means with 95% hierarchical-bootstrap intervals per evaluation cell.

**The hierarchical bootstrap.** Results vary between training seeds (each trains other
networks) and between test episodes. A resample first draws training seeds with
replacement, then, within each drawn seed, episodes with replacement; the statistic is
computed on the resampled table, and the 95% interval is the 2.5–97.5 percentile range over
resamples. Resampling episodes alone (pooling the seeds) would ignore the seed-to-seed
variance. With one training seed it is the ordinary episode bootstrap.

**Pairing.** Every method of an evaluation flies the same episodes, so :func:`paired_means`
draws one set of (seed, episode) indices per resample and applies it to every method: the
interval of a difference or a ratio between methods keeps the pairing.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

#: Per-episode metrics summarised (booleans become rates).
METRICS = (
    "total_reward",
    "conflicts",
    "steps_in_conflict",
    "conflict_free",
    "min_separation",
    "reached_goal",
    "path_length",
    "steps",
    "interventions",
    "intervention_rate",
)
#: Effects against the same method's clean cell, in the summary (paired differences).
EFFECT_METRICS = ("total_reward", "conflict_free")
CELL = ("method", "attack", "eps", "threat_model")
RESAMPLES = 2000
CONFIDENCE = 0.95


def seed_matrix(rows: Sequence[Mapping[str, Any]], metric: str) -> np.ndarray:
    """``(training seeds, episodes)`` values of ``metric`` (seeds and episodes sorted).

    Every seed must have the same episodes (an evaluation flies the same ones for each)."""
    by_seed: dict[Any, dict[Any, float]] = {}
    for r in rows:
        by_seed.setdefault(r["training_seed"], {})[r["episode"]] = float(r[metric])
    if not by_seed:
        return np.empty((0, 0))
    episodes = {tuple(sorted(e)) for e in by_seed.values()}
    if len(episodes) != 1:
        raise ValueError("training seeds of one cell have different episodes")
    (order,) = episodes
    return np.array([[by_seed[s][e] for e in order] for s in sorted(by_seed)])


def hierarchical_indices(
    num_seeds: int, num_episodes: int, resamples: int = RESAMPLES, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Seed indices ``(R, S)`` and episode indices ``(R, S, E)`` of ``resamples`` draws."""
    rng = np.random.default_rng(seed)
    seeds = rng.integers(num_seeds, size=(resamples, num_seeds))
    episodes = rng.integers(num_episodes, size=(resamples, num_seeds, num_episodes))
    return seeds, episodes


def paired_means(
    tables: Mapping[str, np.ndarray], resamples: int = RESAMPLES, seed: int = 0
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Point means and ``(R,)`` bootstrap means of each ``(S, E)`` table, all tables
    resampled with the same indices (they must share their shape: paired episodes)."""
    shapes = {t.shape for t in tables.values()}
    if len(shapes) != 1:
        raise ValueError(f"paired tables need one shape, got {sorted(shapes)}")
    (shape,) = shapes
    if 0 in shape:
        nan = {k: float("nan") for k in tables}
        return nan, {k: np.full(resamples, np.nan) for k in tables}
    s_idx, e_idx = hierarchical_indices(shape[0], shape[1], resamples, seed)
    points = {k: float(t.mean()) for k, t in tables.items()}
    draws = {k: t[s_idx[..., None], e_idx].mean(axis=(1, 2)) for k, t in tables.items()}
    return points, draws


def interval(draws: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The percentile interval of bootstrap draws (NaN draws ignored)."""
    draws = np.asarray(draws, dtype=np.float64)
    draws = draws[np.isfinite(draws)]
    if draws.size == 0:
        return float("nan"), float("nan")
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(draws, [tail, 100 - tail])
    return float(low), float(high)


def bootstrap_statistic(
    tables: Mapping[str, np.ndarray],
    statistic: Callable[[Mapping[str, Any]], Any],
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(estimate, low, high)`` of ``statistic(means by table)`` (vectorised over draws)."""
    points, draws = paired_means(tables, resamples, seed)
    estimate = float(statistic(points))
    low, high = interval(np.asarray(statistic(draws), dtype=np.float64))
    return estimate, low, high


def bootstrap_ci(
    values: Sequence[float] | np.ndarray, resamples: int = RESAMPLES, seed: int = 0
) -> tuple[float, float, float]:
    """``(mean, low, high)`` of a ``(S, E)`` table or a flat list (one seed)."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim == 1:
        x = x[None, :]
    if x.size == 0:
        return (float("nan"),) * 3
    mean = float(x.mean())
    if np.ptp(x) == 0.0:
        return mean, mean, mean
    return bootstrap_statistic({"x": x}, lambda m: m["x"], resamples, seed)


def summarize(
    rows: Sequence[dict[str, Any]], metrics: Sequence[str] = METRICS, seed: int = 0
) -> list[dict[str, Any]]:
    """One row per (method, attack, eps, threat_model): ``n``, ``training_seeds``,
    ``<metric>_mean/_low/_high`` and, for attacked cells, ``<metric>_vs_clean_mean/_low/
    _high`` for :data:`EFFECT_METRICS` (the paired difference from the method's clean cell).
    A metric the rows do not have (a file written before it existed) is NaN in its cell."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(tuple(row.get(k, "none") for k in CELL), []).append(row)
    out = []
    for key, members in groups.items():
        summary: dict[str, Any] = dict(zip(CELL, key, strict=True))
        summary["n"] = len(members)
        summary["training_seeds"] = len({r["training_seed"] for r in members})
        for metric in metrics:
            if any(metric not in r for r in members):  # rows written before the metric was
                summary[f"{metric}_mean"] = summary[f"{metric}_low"] = float("nan")
                summary[f"{metric}_high"] = float("nan")
                continue
            mean, low, high = bootstrap_ci(seed_matrix(members, metric), seed=seed)
            summary[f"{metric}_mean"], summary[f"{metric}_low"], summary[f"{metric}_high"] = (
                mean,
                low,
                high,
            )
        clean = groups.get((key[0], "none", 0.0, "none"))
        for metric in EFFECT_METRICS:
            effect = (float("nan"),) * 3
            if clean is not None and key[1] != "none":
                try:
                    effect = bootstrap_statistic(
                        {
                            "attacked": seed_matrix(members, metric),
                            "clean": seed_matrix(clean, metric),
                        },
                        lambda m: m["attacked"] - m["clean"],
                        seed=seed,
                    )
                except ValueError:  # not the same episodes: no paired effect
                    pass
            for part, value in zip(("mean", "low", "high"), effect, strict=True):
                summary[f"{metric}_vs_clean_{part}"] = value
        out.append(summary)
    return out


def summary_fields(metrics: Sequence[str] = METRICS) -> list[str]:
    return [
        *CELL,
        "n",
        "training_seeds",
        *(f"{m}_{s}" for m in metrics for s in ("mean", "low", "high")),
        *(f"{m}_vs_clean_{s}" for m in EFFECT_METRICS for s in ("mean", "low", "high")),
    ]


# ------------------------------------------------------------------ event rates
# The safety case's statistics (docs/encounters.md): rates of rare events over many
# independent encounters, where a bootstrap would return [0, 0] for a cell without events.


def clopper_pearson(
    events: int, trials: int, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """The exact binomial (Clopper–Pearson) interval of a rate: ``events`` in ``trials``.
    Zero events give ``[0, ≈ 3.7 / n]`` at 95% (two-sided), never ``[0, 0]``."""
    from scipy.stats import binomtest

    if trials < 1:
        return (float("nan"), float("nan"))
    ci = binomtest(int(events), int(trials)).proportion_ci(confidence, method="exact")
    return (float(ci.low), float(ci.high))


def t_interval(values: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Student-t interval of a mean (nan for fewer than two values)."""
    from scipy import stats

    values = np.asarray(values, dtype=np.float64)
    if values.size < 2:
        return (float("nan"), float("nan"))
    mean, sem = values.mean(), stats.sem(values)
    if sem == 0:
        return (float(mean), float(mean))
    low, high = stats.t.interval(confidence, values.size - 1, loc=mean, scale=sem)
    return (float(low), float(high))


def paired_risk_ratio(
    equipped: np.ndarray, reference: np.ndarray, confidence: float = CONFIDENCE
) -> tuple[float, tuple[float, float]]:
    """The risk ratio ``P(event | equipped) / P(event | reference)`` over paired trials
    (the same encounters flown by both), with its interval on the log scale for matched
    pairs: ``SE(ln RR) = √((b + c) / ((a + b)(a + c)))``, ``a`` the pairs with both events,
    ``b`` equipped only, ``c`` reference only. Where either side has no event, 0.5 is added
    to every cell (Haldane's correction); without reference events the ratio is undefined
    (nan). An approximation: read its upper end where the equipped count is small."""
    from scipy.stats import norm

    x, y = np.asarray(equipped, dtype=bool), np.asarray(reference, dtype=bool)
    a, b, c = int((x & y).sum()), int((x & ~y).sum()), int((~x & y).sum())
    if a + c == 0:
        return float("nan"), (float("nan"), float("nan"))
    ratio = (a + b) / (a + c)
    ca, cb, cc = (a + 0.5, b + 0.5, c + 0.5) if a + b == 0 else (a, b, c)
    log_ratio = np.log((ca + cb) / (ca + cc))
    se = np.sqrt((cb + cc) / ((ca + cb) * (ca + cc)))
    z = norm.ppf(0.5 + confidence / 2)
    low = 0.0 if a + b == 0 else float(np.exp(log_ratio - z * se))
    return float(ratio), (low, float(np.exp(log_ratio + z * se)))


#: Fewest exceedances a tail fit is made on.
TAIL_MIN_EXCEEDANCES = 50
#: The share of the smallest separations a tail fit reads, and at most how many.
TAIL_FRACTION = 0.05
TAIL_MAX_EXCEEDANCES = 1000


def tail_rate(
    separation: np.ndarray,
    confidence: float = CONFIDENCE,
    resamples: int = 100,
    seed: int = 0,
) -> dict[str, Any] | None:
    """The probability that the separation falls below 0, estimated from the lower tail of
    its distribution: a generalised Pareto distribution (``scipy.stats.genpareto``, maximum
    likelihood) fitted to the ``k = min(5% n, 1000)`` smallest separations below their threshold
    ``u`` (peaks over threshold), ``P(s < 0) = (k / n) · S_GPD(u)``, with a bootstrap
    interval (encounters resampled, the threshold's rank kept, the fit repeated).

    None where the fit is not needed or not possible: fewer than 50 exceedances (fewer than
    1000 encounters), or a threshold at or below 0 (over 5% of the encounters conflict: the
    count resolves the rate)."""
    from scipy.stats import genpareto

    s = np.sort(np.asarray(separation, dtype=np.float64))
    s = s[np.isfinite(s)]
    n = s.size
    k = min(int(np.ceil(TAIL_FRACTION * n)), TAIL_MAX_EXCEEDANCES)
    if k < TAIL_MIN_EXCEEDANCES:
        return None
    threshold = float(s[k])
    if threshold <= 0.0:
        return None

    def estimate(sample: np.ndarray) -> float:
        lower = np.sort(sample)
        u = lower[k]
        excess = u - lower[:k]  # ≥ 0: how far below the threshold
        if u <= 0 or np.ptp(excess) == 0:
            return float(k / sample.size) if u <= 0 else 0.0
        shape, _, scale = genpareto.fit(excess, *start[0], floc=0.0, **start[1])
        return float(k / sample.size * genpareto.sf(u, shape, loc=0.0, scale=scale))

    start: tuple[Any, ...] = ((), {})
    rate = estimate(s)
    excess = threshold - s[:k]
    if np.ptp(excess) > 0:  # the resamples' fits start from the sample's
        shape, _, scale = genpareto.fit(excess, floc=0.0)
        start = ((shape,), {"scale": scale})
    rng = np.random.default_rng(seed)
    draws = np.array([estimate(rng.choice(s, n)) for _ in range(resamples)])
    low, high = np.quantile(draws, [0.5 - confidence / 2, 0.5 + confidence / 2])
    return {
        "rate": rate,
        "ci": [float(low), float(high)],
        "threshold": threshold,
        "exceedances": k,
    }
