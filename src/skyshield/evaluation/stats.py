"""SkyShield's statistics, in one module: every interval a report, a summary or a claim
shows is computed here, and each quantity gets one.

**Units.** Results vary between training seeds (each trains other networks) and between
test episodes; every training seed flies the same test episodes. The independent units of a
method's result are its training seeds:

* a **mean over episodes** of one cell (:func:`mean_interval`) has the t-interval of the
  crossed seeds × episodes design (:func:`crossed_interval`: the variance between seeds, the
  variance between the shared test episodes and the rest, each from its mean square): the
  fixed planner, the same in every seed, gets the t-interval over its episodes, a method
  whose seeds differ about that of its seeds' means; with one training seed, the
  t-interval over its episodes;
* a **rate** of a yes/no outcome (conflict-free, reached the goal) without variation — no
  event, or nothing but events — has the exact binomial (Clopper–Pearson) interval over the
  cell's distinct episodes, never ``[100, 100]``; with one training seed every rate has it;
* a **claim's effect** (a difference, a ratio, a lead over the best competitor) is computed
  within each training seed and has the t-interval over seeds (:func:`seed_effect`; the
  claims are about the training procedure, judged on the shared test episodes); one training
  seed cannot show it (no interval); an attacked cell's difference from its clean cell in the
  summary is a mean of paired episode differences, with the interval of a mean;
* **rare events over many independent encounters** (the safety case) have the exact binomial
  interval, the matched-pairs risk ratio and the tail estimate at the end of this module.

**Tests of claims.** :func:`p_above` is the one-sided t-test of a mean against a claimed
value (its 2.5% level is the lower end of the two-sided 95% t-interval), and :func:`holm`
adjusts the p-values of one family of claims (Holm's step-down, which controls the chance
of any false confirmation in the family).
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
#: Yes/no outcomes: their rates get the exact binomial interval where they do not vary.
BINARY_METRICS = ("conflict_free", "reached_goal")
CELL = ("method", "attack", "eps", "threat_model")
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


def t_interval(
    values: Sequence[float] | np.ndarray, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """Student-t interval of a mean (NaN for fewer than two values; the mean twice when the
    values do not vary)."""
    from scipy import stats

    values = np.asarray(values, dtype=np.float64)
    if values.size < 2 or not np.all(np.isfinite(values)):
        return (float("nan"), float("nan"))
    mean = float(values.mean())
    if np.ptp(values) == 0:
        return (mean, mean)
    low, high = stats.t.interval(confidence, values.size - 1, loc=mean, scale=stats.sem(values))
    return (float(low), float(high))


def mean_interval(
    table: Sequence[float] | np.ndarray, binary: bool = False, confidence: float = CONFIDENCE
) -> tuple[float, float, float]:
    """``(mean, low, high)`` of a ``(training seeds, episodes)`` table (a flat list: one
    seed), by the rules of the module docstring; ``binary``: the values are yes/no outcomes
    (the interval is then kept inside [0, 1])."""
    x = np.asarray(table, dtype=np.float64)
    if x.ndim == 1:
        x = x[None, :]
    if x.size == 0:
        return (float("nan"),) * 3
    mean = float(x.mean())
    seeds, episodes = x.shape
    if binary and (seeds == 1 or np.ptp(x) == 0):
        # Exact over the distinct episodes (the seeds fly the same ones: they are not
        # independent encounters); with variation across seeds the t-interval below.
        events = round(float(x[0].sum()))
        low, high = clopper_pearson(events, episodes, confidence)
        return mean, low, high
    low, high = t_interval(x[0], confidence) if seeds == 1 else crossed_interval(x, confidence)
    if binary:
        low, high = max(low, 0.0), min(high, 1.0)
    return mean, low, high


def crossed_interval(table: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The t-interval of the grand mean of a ``(seeds, episodes)`` table in which every seed
    flies the same episodes: the two-way crossed random-effects model ``y = μ + a_seed +
    b_episode + e``, whose mean has the variance ``σ²_a/S + σ²_b/E + σ²_e/(S·E)``, each
    component estimated from its ANOVA mean square (truncated at 0), with Satterthwaite's
    degrees of freedom. A method that does not depend on its training seed (the fixed
    planner) gets the t-interval over its episodes; one whose seeds differ, about the
    t-interval of the seeds' means."""
    from scipy import stats

    x = np.asarray(table, dtype=np.float64)
    s, e = x.shape
    if e == 1 or s == 1:  # one episode per seed, or one seed: a t-interval over the values
        return t_interval(x.ravel(), confidence)
    if not np.all(np.isfinite(x)):
        return (float("nan"), float("nan"))
    mean = float(x.mean())
    seed_means, episode_means = x.mean(axis=1), x.mean(axis=0)
    df = np.array([s - 1, e - 1, (s - 1) * (e - 1)], dtype=np.float64)
    residual = x - seed_means[:, None] - episode_means[None, :] + mean
    squares = np.array(
        [
            e * np.sum((seed_means - mean) ** 2),
            s * np.sum((episode_means - mean) ** 2),
            np.sum(residual**2),
        ]
    )
    ms_seed, ms_episode, ms_residual = squares / df
    # S·E·Var(mean) = c · (MS_seed, MS_episode, MS_residual), dropping a component whose
    # estimate is negative (its mean square below the residual's).
    with_seed, with_episode = ms_seed > ms_residual, ms_episode > ms_residual
    c = np.array([with_seed, with_episode, 1.0 - with_seed - with_episode], dtype=np.float64)
    terms = c * np.array([ms_seed, ms_episode, ms_residual])
    total = float(terms.sum())
    if total <= 0:
        return (mean, mean)
    dof = total**2 / float(np.sum(terms**2 / df))
    half = float(stats.t.ppf(0.5 + confidence / 2, dof)) * np.sqrt(total / (s * e))
    return (mean - half, mean + half)


def seed_effect(
    tables: Mapping[str, np.ndarray],
    statistic: Callable[[Mapping[str, np.ndarray]], Any],
    confidence: float = CONFIDENCE,
) -> tuple[float, float, float, np.ndarray]:
    """``(estimate, low, high, per-seed values)`` of an effect computed within each training
    seed: ``statistic`` receives each table's ``(S,)`` per-seed means (the tables are
    ``(S, E)``, paired by seed) and returns the ``(S,)`` effects; the estimate is their mean
    and the interval their t-interval."""
    seeds = {t.shape[0] for t in tables.values()}
    if len(seeds) != 1:
        raise ValueError(f"paired tables need one number of seeds, got {sorted(seeds)}")
    means = {k: np.asarray(t, dtype=np.float64).mean(axis=1) for k, t in tables.items()}
    values = np.atleast_1d(np.asarray(statistic(means), dtype=np.float64))
    return (*values_interval(values, confidence), values)


def values_interval(
    values: Sequence[float] | np.ndarray, confidence: float = CONFIDENCE
) -> tuple[float, float, float]:
    """``(mean, low, high)`` of per-seed values (the t-interval; NaN for one value)."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return (float("nan"),) * 3
    return (float(values.mean()), *t_interval(values, confidence))


def p_above(values: Sequence[float] | np.ndarray, claimed: float = 0.0) -> float:
    """The one-sided p-value of "the mean is at most ``claimed``" against per-seed values
    (Student's t; a p below 2.5% ⇔ the 95% t-interval's lower end lies above ``claimed``).
    Values that do not vary give 0 above the claim and 1 otherwise; fewer than two, NaN."""
    from scipy import stats

    values = np.asarray(values, dtype=np.float64)
    if values.size < 2 or not np.all(np.isfinite(values)):
        return float("nan")
    if np.ptp(values) == 0:
        return 0.0 if values[0] > claimed else 1.0
    return float(stats.ttest_1samp(values, claimed, alternative="greater").pvalue)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values of one family (NaN entries stay NaN and do not
    count): ``p̃_(i) = max_{j ≤ i} min(1, (m − j + 1) p_(j))`` over the sorted finite
    p-values."""
    p = np.asarray(pvalues, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    finite = np.flatnonzero(np.isfinite(p))
    m = finite.size
    order = finite[np.argsort(p[finite], kind="stable")]
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out.tolist()


def summarize(
    rows: Sequence[dict[str, Any]], metrics: Sequence[str] = METRICS
) -> list[dict[str, Any]]:
    """One row per (method, attack, eps, threat_model): ``n``, ``training_seeds``,
    ``<metric>_mean/_low/_high`` (:func:`mean_interval`) and, for attacked cells,
    ``<metric>_vs_clean_mean/_low/_high`` for :data:`EFFECT_METRICS` (the paired difference
    from the method's clean cell, episode by episode, with the interval of its mean).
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
            mean, low, high = mean_interval(
                seed_matrix(members, metric), binary=metric in BINARY_METRICS
            )
            summary[f"{metric}_mean"], summary[f"{metric}_low"], summary[f"{metric}_high"] = (
                mean,
                low,
                high,
            )
        clean = groups.get((key[0], "none", 0.0, "none"))
        for metric in EFFECT_METRICS:
            effect = (float("nan"),) * 3
            if clean is not None and key[1] != "none":
                attacked, reference = seed_matrix(members, metric), seed_matrix(clean, metric)
                if attacked.shape == reference.shape:  # else not the same episodes: no effect
                    effect = mean_interval(attacked - reference)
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
