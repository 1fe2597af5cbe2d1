"""The paper's claims, each judged by a stated rule on per-training-seed effects.

Every claim has one function here that measures its effect within each training seed and
returns :class:`Claim` rows (one per threat model, baseline or ε where the paper's wording
asks for it) with the mean over seeds and its 95% Student-t interval over seeds
(:mod:`skyshield.evaluation.stats`: the same interval every other file gives the quantity).
Verdicts are three-way:

* **confirmed** — the effect is at least the claimed size: the one-sided t-test of "effect ≤
  claim" rejects at 2.5% after Holm's correction within the claim's family (for a family of
  one: the interval's lower end reaches the claim);
* **smaller than claimed** — the effect is above zero (the same test against 0, corrected)
  but not shown to reach the claim;
* **not confirmed** — the effect is not shown to be above zero.

An ordinal claim ("DTS is the safest") has the claimed value 0: it is confirmed when the
margin over the best competitor is shown above zero (a tie is not confirmed). A **family**
is one claim (the ``family`` column: "claim 4", "claim 6", "C7", …):
its rows (threat models, baselines, ε, campaigns) are the tests it makes, and Holm's
step-down controls the chance that any of them is confirmed falsely. One training seed
shows no effect over seeds: its claims are not measurable.

**Cells.** An attack cell (attack, ε, threat model) in which no method differs from its own
clean cell beyond its interval has *no measurable effect*: a method differs when, for its
reward or its conflict-free rate, the attacked mean lies outside the clean cell's 95%
interval *and* the paired difference's interval excludes zero (a paired test alone flags
differences far below the cell's sampling noise, e.g. 0.1 reward units on a ±2 interval),
and a cell in which no method reaches the goal in 5% of its episodes *cannot be won*; both are
reported with the reason and never decide a claim (:func:`cell_status`; shielded methods,
``<method> + shield``, take no part in it).

**The run-time assurance goal** (:func:`shield_goal`) is not one of the paper's claims: with
``--shield`` the report judges it in its own section, met or not met on the numbers.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from skyshield.agents.algorithms import BASELINES
from skyshield.attacks.registry import attack_channel
from skyshield.evaluation.methods import (
    PLANNER,
    REFERENCE,
    baseline_label,
    meta_label,
    method_key,
)
from skyshield.evaluation.stats import (
    clopper_pearson,
    holm,
    mean_interval,
    p_above,
    seed_effect,
    seed_matrix,
    values_interval,
)
from skyshield.meta.registry import SAMPLERS

#: The paper's meta-policy: DTS in calibrated mode.
DTS = meta_label("dts", "calibrated")
#: The baselines the paper compares with.
PAPER_BASELINES = (REFERENCE, *(baseline_label(a) for a in BASELINES))
#: Claim 4 is about the stronger budgets.
STRONG_EPS = 1.5
#: Claim 6 is about ε 2.0 and 2.5.
HIGH_EPS = 2.0
#: A cell where the best method reaches the goal less often than this cannot be won.
WINNABLE_GOAL_RATE = 0.05

MEASURABLE = "measurable"
NO_EFFECT = "no measurable effect"
UNWINNABLE = "cannot be won"


@dataclass
class Claim:
    """One judged claim: the effect with its interval, the paper's value, rule and verdict."""

    claim: str
    threat_model: str
    estimate: float
    low: float
    high: float
    paper: float
    unit: str
    rule: str
    verdict: str
    note: str = ""
    paper_text: str = ""
    #: The claim the row tests (e.g. "claim 4"): Holm's correction runs within it.
    family: str = ""
    #: Training seeds the effect was measured on.
    seeds: int = 0
    #: One-sided p-values of "effect ≤ 0" and "effect ≤ the claim" (raw, then Holm-adjusted
    #: within the family by :func:`judge_families`); NaN where the rule is not a t-test.
    p_zero: float = math.nan
    p_claim: float = math.nan

    def measured(self) -> str:
        if not math.isfinite(self.estimate):
            return "n/a"
        return (
            f"{_fmt(self.estimate, self.unit)} "
            f"[{_fmt(self.low, self.unit)}, {_fmt(self.high, self.unit)}]"
        )

    def paper_value(self) -> str:
        if self.paper_text:
            return self.paper_text
        return "> 0 (ordinal)" if self.paper == 0 else _fmt(self.paper, self.unit)


def _fmt(x: float, unit: str) -> str:
    if unit == "%":
        return f"{100 * x:+.1f}%"
    if unit == "pp":
        return f"{100 * x:+.1f} pp"
    return f"{x:+.3f}" if unit else f"{x:.3f}"


CONFIRMED = "confirmed"
SMALLER = "smaller than claimed"
NOT_CONFIRMED = "not confirmed"
NOT_MEASURABLE = "not measurable"
#: The one-sided level of every test: the lower end of a two-sided 95% interval.
LEVEL = 0.025


def verdict(low: float, high: float, paper: float) -> str:
    """The three-way verdict of a claimed positive effect of size ``paper`` (0: ordinal) from
    its 95% interval, for a claim tested alone: confirmed when the lower end reaches the
    claim (lies above 0 for an ordinal claim), smaller than claimed when it lies above 0."""
    if not (math.isfinite(low) and math.isfinite(high)):
        return NOT_MEASURABLE
    if low <= 0:
        return NOT_CONFIRMED
    return CONFIRMED if low >= paper else SMALLER


def _tested(
    claim: str,
    threat_model: str,
    values: np.ndarray,
    paper: float,
    unit: str,
    rule: str,
    family: str,
    note: str = "",
) -> Claim:
    """A claim row of per-seed effects ``values``, judged by the t-tests (its verdict is
    final once :func:`judge_families` has applied the family's correction)."""
    values = np.asarray(values, dtype=np.float64)
    estimate, low, high = values_interval(values)
    return Claim(
        claim,
        threat_model,
        estimate,
        low,
        high,
        paper,
        unit,
        rule,
        verdict(low, high, paper),
        note,
        family=family,
        seeds=int(values.size),
        p_zero=p_above(values, 0.0),
        p_claim=p_above(values, paper),
    )


def _unmeasured(claim: str, tm: str, paper: float, unit: str, rule: str, family: str, note: str):
    return Claim(
        claim, tm, *(math.nan,) * 3, paper, unit, rule, NOT_MEASURABLE, note, family=family
    )


def judge_families(claims: Sequence[Claim]) -> list[Claim]:
    """The claims with Holm-adjusted p-values and the verdicts they give (module docstring):
    the rows of one family with t-test p-values are corrected together; the others keep the
    verdict of their own rule."""
    out = list(claims)
    families: dict[str, list[int]] = {}
    for i, c in enumerate(out):
        if c.family and math.isfinite(c.p_zero):
            families.setdefault(c.family, []).append(i)
    for rows in families.values():
        zero = holm([out[i].p_zero for i in rows])
        claim = holm([out[i].p_claim for i in rows])
        for i, pz, pc in zip(rows, zero, claim, strict=True):
            c = out[i]
            result = CONFIRMED if pc < LEVEL else SMALLER if pz < LEVEL else NOT_CONFIRMED
            out[i] = dataclasses.replace(c, p_zero=pz, p_claim=pc, verdict=result)
    return out


# ---------------------------------------------------------------------- cells
def cell_key(row: Mapping[str, Any]) -> tuple[str, float, str]:
    return (str(row["attack"]), float(row["eps"]), str(row.get("threat_model", "none")))


def cell_status(summary: Sequence[Mapping[str, Any]]) -> dict[tuple, tuple[str, str]]:
    """``(status, reason)`` of every attacked cell (see the module docstring)."""
    cells: dict[tuple, list[Mapping[str, Any]]] = {}
    clean = {r["method"]: r for r in summary if r["attack"] == "none"}
    for row in summary:
        # The paper's methods decide a cell: never the hindsight reference, nor a shielded
        # method (``--shield`` must not change which cells decide the paper's claims).
        what = method_key(row["method"])
        if row["attack"] != "none" and what.kind != "hindsight" and not what.shielded:
            cells.setdefault(cell_key(row), []).append(row)
    status = {}
    for key, rows in cells.items():
        best_goal = max(float(r["reached_goal_mean"]) for r in rows)
        moved = [
            r["method"]
            for r in rows
            if r["method"] in clean
            and any(_differs(r, clean[r["method"]], m) for m in ("total_reward", "conflict_free"))
        ]
        if best_goal < WINNABLE_GOAL_RATE:
            status[key] = (
                UNWINNABLE,
                f"no method reaches the goal in "
                f"{WINNABLE_GOAL_RATE:.0%} of episodes (best "
                f"{best_goal:.0%})",
            )
        elif not moved:
            status[key] = (
                NO_EFFECT,
                "no method's reward or conflict-free rate differs from "
                "its clean cell beyond the 95% interval",
            )
        else:
            status[key] = (MEASURABLE, f"{len(moved)}/{len(rows)} methods differ from clean")
    return status


def _differs(attacked: Mapping[str, Any], clean: Mapping[str, Any], metric: str) -> bool:
    mean = float(attacked[f"{metric}_mean"])
    outside = not float(clean[f"{metric}_low"]) <= mean <= float(clean[f"{metric}_high"])
    paired = (
        float(attacked[f"{metric}_vs_clean_low"]) > 0
        or float(attacked[f"{metric}_vs_clean_high"]) < 0
    )
    return outside and paired


class Episodes:
    """Episode rows indexed by cell and method, as paired ``(seeds, episodes)`` tables."""

    def __init__(self, rows: Sequence[Mapping[str, Any]]) -> None:
        self.cells: dict[tuple, dict[str, list[Mapping[str, Any]]]] = {}
        for r in rows:
            self.cells.setdefault(cell_key(r), {}).setdefault(str(r["method"]), []).append(r)

    def methods(self, key: tuple) -> list[str]:
        return sorted(self.cells.get(key, {}))

    def has(self, key: tuple, method: str) -> bool:
        return method in self.cells.get(key, {})

    def table(
        self, keys: Sequence[tuple], method: str, metric: str, seeds: Sequence[Any] | None = None
    ) -> np.ndarray:
        """The cells ``keys`` of one method side by side: ``(S, E·len(keys))`` (only the
        training ``seeds`` given, if any)."""

        def rows(key: tuple) -> list[Mapping[str, Any]]:
            found = self.cells[key][method]
            return found if seeds is None else [r for r in found if r["training_seed"] in seeds]

        return np.concatenate([seed_matrix(rows(k), metric) for k in keys], axis=1)

    def seeds(self, key: tuple, method: str) -> list[Any]:
        """The training seeds of one method's rows in cell ``key``."""
        return sorted({r["training_seed"] for r in self.cells[key][method]})

    def threat_models(self, attack: str) -> list[str]:
        return sorted({k[2] for k in self.cells if k[0] == attack})

    def eps_values(self, attack: str) -> list[float]:
        return sorted({k[1] for k in self.cells if k[0] == attack})


# --------------------------------------------------------------------- claims
def claim_delta_h(manifests: Sequence[Mapping[str, Any]]) -> list[Claim]:
    """Claim 1: ΔH falls with α and the α = 0.5 member is dropped (the others kept)."""
    slopes, pattern, all_dropped = [], [], []
    for m in manifests:
        rows = [r for r in m["delta_h"] if r["alpha"] > 0]
        finite = [(r["alpha"], r["delta_h"]) for r in rows if r["delta_h"] is not None]
        if len(finite) >= 2:
            a, d = np.array(finite).T
            slopes.append(float(np.polyfit(a, d, 1)[0]))
        kept = {round(r["alpha"], 9): bool(r["kept"]) for r in rows}
        all_dropped.append(bool(kept) and not any(kept.values()))
        pattern.append(kept.get(0.5) is False and any(v for a, v in kept.items() if a < 0.5))
    name = "ΔH falls with α and α = 0.5 is dropped"
    rule = (
        "the slope of ΔH vs α over training seeds shown below 0 (t-test) and the pattern "
        "(α = 0.5 dropped, some smaller α kept) in a majority of seeds (exact binomial "
        "interval of its share above 50%) → confirmed; the slope alone → smaller than "
        "claimed; otherwise not confirmed"
    )
    if len(slopes) < 2:
        return [
            _unmeasured(name, "n/a", 0.0, "", rule, "claim 1", "fewer than two seeds with a slope")
        ]
    estimate, low, high = values_interval(slopes)
    share_low = clopper_pearson(sum(pattern), len(pattern))[0]
    falls = p_above(-np.asarray(slopes), 0.0) < LEVEL  # the claimed effect: a negative slope
    result = CONFIRMED if falls and share_low > 0.5 else SMALLER if falls else NOT_CONFIRMED
    note = (
        f"α = 0.5 dropped with a smaller α kept in {sum(pattern)}/{len(pattern)} seeds; "
        f"every α dropped in {sum(all_dropped)}/{len(all_dropped)}"
    )
    return [
        Claim(
            name,
            "n/a",
            estimate,
            low,
            high,
            0.0,
            "",
            rule,
            result,
            note,
            paper_text="slope < 0, α = 0.5 dropped",
            family="claim 1",
            seeds=len(slopes),
        )
    ]


def claim_linear_shift(calibrations: Sequence[Mapping[str, Any]]) -> list[Claim]:
    """Claim 2: the DDPG reference's W1 shift grows about linearly in ε (Pearson r)."""
    rs = []
    for c in calibrations:
        d = np.asarray(c["shifts"], dtype=np.float64)[:, 0]
        rs.append(float(np.corrcoef(c["schedule"], d)[0, 1]) if np.ptp(d) > 0 else 0.0)
    name = "the W1 value shift grows ~linearly in ε"
    rule = "Pearson r of the DDPG shift vs ε per seed; paper: linear (r ≥ 0.9)"
    return [_tested(name, "n/a", np.asarray(rs), 0.9, "", rule, "claim 2", f"{len(rs)} seeds")]


def claim_least_shifted(calibrations: Sequence[Mapping[str, Any]]) -> list[Claim]:
    """Claim 3: the least-shifted member changes with ε (in how many seeds)."""
    changes = [len(set(c["least_shifted"])) > 1 for c in calibrations]
    name = "the least-shifted member changes with ε"
    rule = (
        "share of seeds with more than one least-shifted arm over the schedule, exact "
        "binomial interval: above 50% → confirmed; above 0 → smaller than claimed"
    )
    if not changes:
        return [_unmeasured(name, "n/a", 0.5, "%", rule, "claim 3", "no calibration")]
    share = float(np.mean(changes))
    low, high = clopper_pearson(sum(changes), len(changes))
    result = CONFIRMED if low > 0.5 else SMALLER if low > 0 else NOT_CONFIRMED
    return [
        Claim(
            name,
            "n/a",
            share,
            low,
            high,
            0.5,
            "%",
            rule,
            result,
            "; ".join(" → ".join(c["least_shifted"]) for c in calibrations),
            paper_text="changes (in a majority of seeds)",
            family="claim 3",
            seeds=len(changes),
        )
    ]


def _pgd_cells(episodes: Episodes, status, tm: str, eps_filter) -> tuple[list, list]:
    keys = [
        ("pgd", e, tm)
        for e in episodes.eps_values("pgd")
        if eps_filter(e) and ("pgd", e, tm) in episodes.cells
    ]
    usable = [k for k in keys if status.get(k, (MEASURABLE,))[0] == MEASURABLE]
    return usable, [k for k in keys if k not in usable]


def _excluded(keys) -> str:
    return ("; excluded (flagged cells): " + ", ".join(f"ε {k[1]:g}" for k in keys)) if keys else ""


def claim_pgd_gain(episodes: Episodes, status) -> list[Claim]:
    """Claim 4: under stronger PGD (ε ≥ 1.5) the DTS meta-policy gains ~50% reward over each
    baseline (relative to |baseline reward|)."""
    out = []
    for tm in episodes.threat_models("pgd"):
        keys, dropped = _pgd_cells(episodes, status, tm, lambda e: e >= STRONG_EPS)
        for base in PAPER_BASELINES:
            name = f"under PGD (ε ≥ {STRONG_EPS:g}) DTS gains ~50% reward over {base}"
            rule = "(R_DTS − R_base) / abs(R_base) per seed over the ε ≥ 1.5 cells; paper +50%"
            if not keys or not all(episodes.has(k, DTS) and episodes.has(k, base) for k in keys):
                out.append(
                    _unmeasured(
                        name,
                        tm,
                        0.5,
                        "%",
                        rule,
                        "claim 4",
                        "no usable cell" + _excluded(dropped),
                    )
                )
                continue
            *_, values = seed_effect(
                {
                    "dts": episodes.table(keys, DTS, "total_reward"),
                    "base": episodes.table(keys, base, "total_reward"),
                },
                lambda m: (m["dts"] - m["base"]) / np.abs(m["base"]),
            )
            note = "ε " + ", ".join(f"{k[1]:g}" for k in keys) + _excluded(dropped)
            out.append(_tested(name, tm, values, 0.5, "%", rule, "claim 4", note))
    return out


def claim_pgd_conflict_free(episodes: Episodes, status) -> list[Claim]:
    """Claim 5: under PGD DTS has ~5 pp more conflict-free episodes than AdvDDPG and ~10 pp
    more than PR-MDP, per ε."""
    out = []
    for tm in episodes.threat_models("pgd"):
        keys, dropped = _pgd_cells(episodes, status, tm, lambda e: True)
        for other, claimed in (("AdvDDPG", 0.05), ("PR-MDP", 0.10)):
            for key in keys:
                name = (
                    f"under PGD DTS has ~{100 * claimed:.0f} pp more conflict-free "
                    f"episodes than {other} (ε {key[1]:g})"
                )
                rule = f"DTS − {other} conflict-free rate; paper +{100 * claimed:.0f} pp"
                if not (episodes.has(key, DTS) and episodes.has(key, other)):
                    continue
                *_, values = seed_effect(
                    {
                        "dts": episodes.table([key], DTS, "conflict_free"),
                        "other": episodes.table([key], other, "conflict_free"),
                    },
                    lambda m: m["dts"] - m["other"],
                )
                out.append(_tested(name, tm, values, claimed, "pp", rule, "claim 5"))
            if dropped:
                out.append(
                    _unmeasured(
                        f"under PGD DTS has more conflict-free episodes than {other}",
                        tm,
                        claimed,
                        "pp",
                        "",
                        "claim 5",
                        _excluded(dropped).lstrip("; "),
                    )
                )
    return out


def claim_safest_sampler(episodes: Episodes, status) -> list[Claim]:
    """Claim 6: DTS is the safest sampler (calibrated mode) at ε 2.0 and 2.5, per ε: the
    margin of DTS's conflict-free rate over the best other sampler, recomputed in every
    resample."""
    out = []
    for tm in episodes.threat_models("pgd"):
        keys, _ = _pgd_cells(episodes, status, tm, lambda e: e >= HIGH_EPS)
        for key in keys:
            samplers = [
                m
                for m in episodes.methods(key)
                if m != DTS and any(m == meta_label(name, "calibrated") for name in SAMPLERS)
            ]
            if not episodes.has(key, DTS) or not samplers:
                continue
            tables = {m: episodes.table([key], m, "conflict_free") for m in [DTS, *samplers]}
            *_, values = seed_effect(tables, _lead_over_best(DTS, tuple(samplers)))
            out.append(
                _tested(
                    f"DTS is the safest sampler (ε {key[1]:g})",
                    tm,
                    values,
                    0.0,
                    "pp",
                    "DTS conflict-free rate − the best other calibrated sampler's in the "
                    "same seed; confirmed when shown above 0 (ties are not)",
                    "claim 6",
                    f"against {len(samplers)} samplers",
                )
            )
    return out


def claim_gnss(episodes: Episodes, status) -> list[Claim]:
    """Claim 7: DTS is the best method under GNSS spoofing, against the paper's baselines
    (DDPG, PR-MDP, NR-MDP, AdvDDPG), in every spoofing cell that measures something."""
    out = []
    keys = sorted(k for k in episodes.cells if k[0].startswith("gnss-"))
    for key in keys:
        name = f"DTS is the best method under GNSS spoofing ({key[0]})"
        rule = (
            "R_DTS − the best of DDPG, PR-MDP, NR-MDP, AdvDDPG in the same seed; confirmed "
            "when shown above 0"
        )
        state, reason = status.get(key, (MEASURABLE, ""))
        bases = [b for b in PAPER_BASELINES if episodes.has(key, b)]
        if state != MEASURABLE or not episodes.has(key, DTS) or not bases:
            excluded = _unmeasured(
                name,
                key[2],
                0.0,
                "",
                rule,
                "claim 7",
                f"{state}: {reason}" if state != MEASURABLE else "DTS or the baselines missing",
            )
            out.append(dataclasses.replace(excluded, verdict="excluded"))
            continue
        tables = {m: episodes.table([key], m, "total_reward") for m in [DTS, *bases]}
        *_, values = seed_effect(tables, _lead_over_best(DTS, tuple(bases)))
        out.append(
            _tested(name, key[2], values, 0.0, "", rule, "claim 7", f"against {', '.join(bases)}")
        )
    return out


def evaluate_claims(
    rows: Sequence[Mapping[str, Any]],
    summary: Sequence[Mapping[str, Any]],
    manifests: Sequence[Mapping[str, Any]],
    calibrations: Sequence[Mapping[str, Any]],
    campaigns: Sequence[tuple[Mapping[str, Any], Sequence[Mapping[str, Any]]]] = (),
) -> list[Claim]:
    """Every claim of the paper, judged (see the module docstring); ``campaigns`` are
    ``(campaign.json, flights.csv rows)`` pairs for claim C7."""
    episodes, status = Episodes(rows), cell_status(summary)
    return judge_families(
        [
            *claim_delta_h(manifests),
            *claim_linear_shift(calibrations),
            *claim_least_shifted(calibrations),
            *claim_pgd_gain(episodes, status),
            *claim_pgd_conflict_free(episodes, status),
            *claim_safest_sampler(episodes, status),
            *claim_gnss(episodes, status),
            *(c for summary, flights in campaigns for c in claim_campaign(summary, flights)),
        ]
    )


def _campaign_tables(
    rows: Sequence[Mapping[str, Any]],
    summary: Mapping[str, Any],
    methods: Sequence[str],
    flights: Sequence[int] | None,
) -> dict[str, np.ndarray]:
    """``(seeds, replicas)`` mean total reward per method over ``flights`` (None: all).

    The arms are named per training seed (``ddpg-seed1``…); ``arm<k>`` is the k-th arm of
    every seed (the order of ``member_rewards``), so that tables pair across seeds. Seeds may
    keep different numbers of members (the ΔH rule is applied per seed): an arm a seed does
    not have is −inf in that seed's rows, so it is never that seed's best."""
    arms_of = {
        int(seed): list(per["member_rewards"])
        for seed, per in zip(summary["training_seeds"], summary["per_seed"], strict=True)
    }
    alias = {
        (seed, name): f"arm{k}" for seed, names in arms_of.items() for k, name in enumerate(names)
    }
    keep = None if flights is None else {int(f) for f in flights}
    sums: dict[str, dict[tuple[int, int], list[float]]] = {m: {} for m in methods}
    for r in rows:
        seed = int(r["training_seed"])
        method = alias.get((seed, r["method"]), r["method"])
        if method in sums and (keep is None or int(r["flight"]) in keep):
            sums[method].setdefault((seed, int(r["replica"])), []).append(float(r["total_reward"]))
    seeds = sorted(arms_of)
    replicas = sorted({int(r["replica"]) for r in rows})
    tables = {}
    for m, by_key in sums.items():
        absent = [s for s in seeds if m.startswith("arm") and int(m[3:]) >= len(arms_of[s])]
        tables[m] = np.array(
            [[-np.inf if s in absent else np.mean(by_key[(s, e)]) for e in replicas] for s in seeds]
        )
    return tables


def claim_campaign(summary: Mapping[str, Any], rows: Sequence[Mapping[str, Any]]) -> list[Claim]:
    """Claim C7 on one attack campaign (:mod:`skyshield.evaluation.campaign`): the adaptive
    meta-policy against the best fixed member and the calibrated DTS mixture over the whole
    campaign, and, for missions, whether it recovers after each change (its gap to the
    segment's best member shrinks from a segment's first flight to its last) and ends each
    segment above the calibrated mixture (the "antifragile" reading). Each effect is taken
    within a training seed (over its UAVs and flights); the interval is the t-interval over
    seeds, the one ``campaign.json`` gives the same quantity."""
    name = summary["campaign"]
    arms = max(len(per["member_rewards"]) for per in summary["per_seed"])
    members = [f"arm{k}" for k in range(arms)]
    note = (
        f"segment-best fraction {summary['segment_best_fraction']:.2f} (calibrated "
        f"{summary['calibrated_segment_best_fraction']:.2f}); {summary['flights']} flights × "
        f"{summary['replicas']} UAVs"
    )
    tables = _campaign_tables(rows, summary, [*members, "adaptive", "calibrated"], None)

    def judged(label: str, effect: tuple, rule: str, text: str = "") -> Claim:
        return _tested(
            f"C7 {name}: {label}", "campaign", effect[3], 0.0, "reward", rule, "C7", text
        )

    claims = [
        judged(
            "adaptive ≥ the best fixed member",
            seed_effect(tables, _lead_over_best("adaptive", members)),
            "adaptive − its seed's best member alone (in hindsight, over the whole campaign) > 0",
            note,
        ),
        judged(
            "adaptive > the calibrated DTS mixture",
            seed_effect(tables, lambda m: m["adaptive"] - m["calibrated"]),
            "adaptive − calibrated DTS (mean reward per flight) > 0",
            note,
        ),
    ]
    if summary["kind"] != "mission":
        return claims
    segments = _segment_flights(rows)
    firsts = [f[0] for f in segments[1:]]
    lasts = [f[-1] for f in segments[1:]]
    gaps = {"first": _gap_table(rows, summary, firsts), "last": _gap_table(rows, summary, lasts)}
    late = _campaign_tables(rows, summary, ["adaptive", "calibrated"], lasts)
    claims += [
        judged(
            "recovers after a change",
            seed_effect(gaps, lambda m: m["last"] - m["first"]),
            "gap to the segment's best member, last flight − first flight of each segment "
            "after a change, > 0",
            f"segments of {sorted({len(f) for f in segments})} flights; gap on the first "
            f"flight {gaps['first'].mean():+.2f}, on the last {gaps['last'].mean():+.2f}",
        ),
        judged(
            "ends each segment above the calibrated mixture",
            seed_effect(late, lambda m: m["adaptive"] - m["calibrated"]),
            "adaptive − calibrated DTS on the last flight of each segment after a change > 0 "
            "(the antifragile reading)",
        ),
    ]
    return claims


def _segment_flights(rows: Sequence[Mapping[str, Any]]) -> list[list[int]]:
    """The flights of each segment, in order (from ``flights.csv``'s ``segment`` column)."""
    by_segment: dict[int, set[int]] = {}
    for r in rows:
        by_segment.setdefault(int(r["segment"]), set()).add(int(r["flight"]))
    return [sorted(by_segment[k]) for k in sorted(by_segment)]


def _gap_table(
    rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any], flights: Sequence[int]
) -> np.ndarray:
    """``(seeds, replicas)``: the adaptive meta-policy's reward minus its seed's best member
    on the flight's segment, averaged over ``flights``."""
    best = {
        int(seed): [seg["best_member"] for seg in per["per_segment"]]
        for seed, per in zip(summary["training_seeds"], summary["per_seed"], strict=True)
    }
    reward, segment_of = {}, {}
    for r in rows:
        f = int(r["flight"])
        segment_of[f] = int(r["segment"])
        reward[(int(r["training_seed"]), r["method"], f, int(r["replica"]))] = float(
            r["total_reward"]
        )
    seeds = sorted(best)
    replicas = sorted({int(r["replica"]) for r in rows})
    return np.array(
        [
            [
                np.mean(
                    [
                        reward[(s, "adaptive", f, e)] - reward[(s, best[s][segment_of[f]], f, e)]
                        for f in flights
                    ]
                )
                for e in replicas
            ]
            for s in seeds
        ]
    )


def _best(means: Mapping[str, Any], names: Sequence[str]) -> Any:
    """The largest of ``means[name]`` (scalars or per-resample arrays)."""
    return np.max(np.stack([np.asarray(means[n]) for n in names]), axis=0)


def _lead_over_best(name: str, others: Sequence[str]) -> Callable[[Mapping[str, Any]], Any]:
    """The effect ``means[name]`` − the best of ``means[others]`` (per seed)."""
    return lambda means: means[name] - _best(means, others)


# ------------------------------------------------------- run-time assurance goal
#: The shield's goal: every shielded method at least this conflict-free rate in
#: the clean cell and every observation-attack cell ...
SHIELD_CONFLICT_FREE = 0.99
#: ... with a mean reward at least the planner's in the same cell (the learned efficiency is
#: kept). Point estimates decide; the intervals are reported beside them.
_TOLERANCE = 1e-9


@dataclass(frozen=True)
class ShieldCheck:
    """One shielded method in one cell against the goal: ``(estimate, low, high)`` of its
    conflict-free rate, of its reward minus the planner's (paired, the same episodes) and of
    its interventions per episode."""

    method: str
    cell: tuple[str, float, str]
    conflict_free: tuple[float, float, float]
    reward_vs_planner: tuple[float, float, float]
    interventions: tuple[float, float, float]
    #: ``(k, n)``: of the cell's ``n`` distinct encounters (episodes; every training seed
    #: flies the same ones), ``k`` conflict-free in every seed's flight.
    encounters: tuple[int, int] = (0, 0)

    @property
    def encounter_interval(self) -> tuple[float, float]:
        """The exact (Clopper–Pearson) 95% interval of the conflict-free rate over distinct
        encounters: all that ``n`` encounters can show (0 conflicts in 100 bound the rate of
        conflict-free encounters below at 96.4%, never at 100%)."""
        from skyshield.evaluation.stats import clopper_pearson

        return clopper_pearson(*self.encounters)

    @property
    def safe(self) -> bool:
        return self.conflict_free[0] >= SHIELD_CONFLICT_FREE - _TOLERANCE

    @property
    def efficient(self) -> bool:
        return self.reward_vs_planner[0] >= -_TOLERANCE

    @property
    def passes(self) -> bool:
        return self.safe and self.efficient


@dataclass(frozen=True)
class ShieldGoal:
    """The goal judged over every shielded method × goal cell (:func:`shield_goal`)."""

    checks: tuple[ShieldCheck, ...]
    missing: tuple[str, ...] = ()  # why a part could not be measured (e.g. no planner rows)

    @property
    def measurable(self) -> bool:
        return bool(self.checks) and not self.missing

    @property
    def met(self) -> bool:
        return self.measurable and all(c.passes for c in self.checks)

    @property
    def verdict(self) -> str:
        return "not measurable" if not self.measurable else "met" if self.met else "not met"

    def methods(self) -> list[str]:
        return sorted({c.method for c in self.checks})

    def of(self, method: str) -> list[ShieldCheck]:
        return [c for c in self.checks if c.method == method]


def shield_goal_cell(key: tuple) -> bool:
    """The cells the goal covers: clean and every observation attack (not GNSS spoofing: the
    shield trusts the position fix, docs/safety.md)."""
    return attack_channel(str(key[0])) != "position"


def shield_goal(rows: Sequence[Mapping[str, Any]]) -> ShieldGoal:
    """The run-time assurance goal on the episode rows of an evaluation with the shield: for
    every ``<method> + shield`` in the clean and observation-attack cells, conflict-free ≥
    :data:`SHIELD_CONFLICT_FREE` and mean reward ≥ the planner's in that cell. The planner
    is the reference, so the shielded planner (the planner, bar the rare steps where the
    monitor predicts the planner itself to breach and flies the recovery grid) is shown,
    not checked against itself. Intervals: :func:`~skyshield.evaluation.stats.mean_interval`
    (over training seeds; the reward paired with the planner episode by episode); beside them
    each check carries the exact interval over the cell's distinct encounters
    (``encounter_interval``)."""
    episodes = Episodes(rows)
    checks, missing = [], []
    for key in sorted(k for k in episodes.cells if shield_goal_cell(k)):
        shielded = [
            m
            for m in episodes.methods(key)
            if method_key(m).shielded and method_key(m).kind != "planner"
        ]
        if not shielded:
            continue
        if not episodes.has(key, PLANNER):
            missing.append(f"no {PLANNER} rows in {cell_name(key)}")
            continue
        for method in shielded:
            # A member the ΔH rule dropped in some seeds is paired on the seeds it flew in.
            planner = episodes.table([key], PLANNER, "total_reward", episodes.seeds(key, method))
            reward = episodes.table([key], method, "total_reward")
            free = episodes.table([key], method, "conflict_free").astype(bool).all(axis=0)
            checks.append(
                ShieldCheck(
                    method,
                    key,
                    mean_interval(episodes.table([key], method, "conflict_free"), binary=True),
                    mean_interval(reward - planner),
                    mean_interval(episodes.table([key], method, "interventions")),
                    (int(free.sum()), int(free.size)),
                )
            )
    return ShieldGoal(tuple(checks), tuple(missing))


def cell_name(key: tuple) -> str:
    """``clean``, ``PGD ε 2, white-box``, ``gnss-drift``: a cell as the report names it."""
    attack, eps, tm = key
    if attack == "none":
        return "clean"
    if attack_channel(str(attack)) == "position":
        return str(attack)
    return f"{str(attack).upper()} ε {float(eps):g}, {tm}"
