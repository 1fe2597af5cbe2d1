"""The constrained learners (`paper-safe`) beside the paper's (`paper`), alone and shielded.

Reads the two runs' shield evaluations, flown by the same script on the same cells, episodes
and attack draws with the same code (`docs/results/paper-3seeds/shield/evaluate_shield.py`,
`--cells 0,5`: clean and PGD-50 ε 2.5 under both threat models, `test` scenario, 100 episodes
per training seed, three training seeds), and writes `comparison.md`: per method and cell
the conflict-free rate and the mean reward unshielded and shielded, and the share of steps
the shield flew (the intervention rate), each with its 95% interval over training
seeds (`skyshield.evaluation.stats.mean_interval`); then the goals of constrained training judged on them.

    python docs/results/paper-safe-3seeds/compare.py \\
        runs/paper-3seeds-shield/test runs/paper-safe-3seeds-shield/test

or, from the committed files, ``compare.py docs/results/paper-3seeds/shield/test
docs/results/paper-safe-3seeds/shield`` (a directory holding ``summary.csv`` or
``results/summary.csv``).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SHIELD = " + shield"
CELLS = [
    ("none", "0.0", "none", "clean"),
    ("pgd", "2.5", "grey-box", "PGD ε 2.5, grey-box"),
    ("pgd", "2.5", "white-box", "PGD ε 2.5, white-box"),
]
META = "meta DTS (calibrated)"
PLANNER = "IFDS planner"


def read(run: Path) -> dict[tuple, dict[str, float]]:
    path = run / "results" / "summary.csv"
    with (path if path.is_file() else run / "summary.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for r in rows:
        key = (r["method"], r["attack"], str(float(r["eps"])), r["threat_model"])
        out[key] = {
            k: float(v)
            for k, v in r.items()
            if k.endswith(("_mean", "_low", "_high")) or k == "training_seeds"
        }
    return out


def fmt(row: dict[str, float] | None, metric: str, percent: bool) -> str:
    if row is None:
        return "–"
    m, lo, hi = (row[f"{metric}_{s}"] for s in ("mean", "low", "high"))
    if percent:
        return f"{100 * m:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"
    return f"{m:.2f} [{lo:.2f}, {hi:.2f}]"


def methods(table) -> list[str]:
    names = sorted({k[0] for k in table if not k[0].endswith(SHIELD)})
    return [n for n in names if n != PLANNER] + [PLANNER]


def section(paper, safe, cell) -> list[str]:
    attack, eps, tm, title = cell
    lines = [f"### {title}", ""]
    lines.append(
        "| method | run | conflict-free | reward | conflict-free + shield | reward + shield "
        "| shield flew (share of steps) |"
    )
    lines.append("|---|---|---|---|---|---|---|")
    for name in methods(paper):
        for label, table in (("paper", paper), ("paper-safe", safe)):
            alone = table.get((name, attack, eps, tm))
            shielded = table.get((name + SHIELD, attack, eps, tm))
            if alone is None and shielded is None:
                continue
            lines.append(
                f"| {name} | {label} | {fmt(alone, 'conflict_free', True)} | "
                f"{fmt(alone, 'total_reward', False)} | "
                f"{fmt(shielded, 'conflict_free', True)} | "
                f"{fmt(shielded, 'total_reward', False)} | "
                f"{fmt(shielded, 'intervention_rate', True)} |"
            )
    return [*lines, ""]


def learned(table) -> list[str]:
    return [m for m in methods(table) if m not in (PLANNER, "best member (hindsight)")]


def goals(paper, safe) -> list[str]:
    """The constrained-training goals, judged on point estimates (intervals beside them)."""
    clean, white = CELLS[0], CELLS[2]

    def value(table, name, cell, metric, shield=False):
        row = table.get((name + (SHIELD if shield else ""), *cell[:3]))
        return None if row is None else row[f"{metric}_mean"]

    out = ["## Goals of constrained training", ""]
    members = [m for m in learned(safe) if m != META and m != "best member (hindsight)"]

    def both(m: str) -> float:  # the best member is the one whose worse criterion is best
        cf_clean = value(safe, m, clean, "conflict_free") or 0.0
        cf_white = value(safe, m, white, "conflict_free") or 0.0
        return min(cf_clean / 0.95, cf_white / 0.80)

    best = max(members, key=both)
    seeds = int(safe[(best, *clean[:3])]["training_seeds"])
    checks = []
    for name in (best, META):
        cf_clean = value(safe, name, clean, "conflict_free")
        cf_white = value(safe, name, white, "conflict_free")
        checks.append(
            (
                f"unshielded {name} (paper-safe): clean conflict-free ≥ 95%",
                cf_clean is not None and cf_clean >= 0.95,
                fmt(safe.get((name, *clean[:3])), "conflict_free", True),
            )
        )
        checks.append(
            (
                f"unshielded {name} (paper-safe): PGD ε 2.5 white-box conflict-free ≥ 80%",
                cf_white is not None and cf_white >= 0.80,
                fmt(safe.get((name, *white[:3])), "conflict_free", True),
            )
        )
    rewards = {
        run: [value(t, m, clean, "total_reward") for m in learned(t) if m != META]
        for run, t in (("paper", paper), ("paper-safe", safe))
    }
    mean = {k: sum(v) / len(v) for k, v in rewards.items() if v and None not in v}
    if len(mean) == 2:
        drop = (mean["paper"] - mean["paper-safe"]) / abs(mean["paper"])
        checks.append(
            (
                "unshielded clean reward of the constrained members within 5% of the "
                "unconstrained ones' (mean over members)",
                drop <= 0.05,
                f"{mean['paper-safe']:.2f} vs {mean['paper']:.2f} ({100 * drop:+.1f}% lower)",
            )
        )
    for cell, limit in ((clean, 0.10), (white, 0.25)):
        rates = {m: value(safe, m, cell, "intervention_rate", True) for m in learned(safe)}
        worst = max(rates, key=lambda m: rates[m] or 0.0)
        checks.append(
            (
                f"shielded, {cell[3]}: intervention rate ≤ {100 * limit:.0f}% for every "
                f"constrained method (highest: {worst})",
                all(r is not None and r <= limit for r in rates.values()),
                fmt(safe.get((worst + SHIELD, *cell[:3])), "intervention_rate", True),
            )
        )
    for cell in (clean, white):
        worse = []
        for m in learned(safe):
            cf_s = value(safe, m, cell, "conflict_free", True)
            cf_p = value(paper, m, cell, "conflict_free", True)
            r_s = value(safe, m, cell, "total_reward", True)
            r_p = value(paper, m, cell, "total_reward", True)
            if None in (cf_s, cf_p, r_s, r_p):
                continue
            if cf_s < cf_p or r_s < r_p:
                worse.append(
                    f"{m} ({100 * cf_s:.1f}% vs {100 * cf_p:.1f}%, {r_s:.2f} vs {r_p:.2f})"
                )
        checks.append(
            (
                f"shielded, {cell[3]}: conflict-free and reward no worse than the shielded "
                "unconstrained method's, for every method",
                not worse,
                "worse: " + "; ".join(worse) if worse else "none worse",
            )
        )
    out += [
        f"The best constrained member is judged as the one whose weaker criterion is the best "
        f"({best}: {seeds} training seed{'s' * (seeds != 1)}; a member the ΔH rule dropped in a "
        "seed flies in the others only). Point estimates decide, intervals beside them.",
        "",
        "| goal | met | measured |",
        "|---|---|---|",
    ]
    out += [
        f"| {text} | {'yes' if ok else '**no**'} | {measured} |" for text, ok, measured in checks
    ]
    return [*out, ""]


def main() -> None:
    paper_run, safe_run = (Path(a) for a in sys.argv[1:3])
    paper, safe = read(paper_run), read(safe_run)
    lines = [
        "# Constrained learners (`paper-safe`) beside the paper's (`paper`)",
        "",
        "Both runs' agents (three training seeds each) fly the `test` scenario's 100 "
        "evaluation episodes per seed, alone and behind the run-time assurance shield "
        "(`ShieldConfig()` defaults), under the same attack draws, with the same code. "
        "Intervals: 95% Student-t over the training seeds' means (a rate without "
        "variation: the exact binomial interval over the 100 episodes). "
        "'shield flew': the share of steps the shield flew another action than the "
        "method's. Generated by `compare.py` from the two runs' `summary.csv`.",
        "",
    ]
    lines += goals(paper, safe)
    for cell in CELLS:
        lines += section(paper, safe, cell)
    from skyshield.io import atomic_write_text

    atomic_write_text(HERE / "comparison.md", "\n".join(lines))
    print(HERE / "comparison.md")


if __name__ == "__main__":
    main()
