"""The safety case's page: safety.md (risk-ratio tables) and the miss-distance tail figure."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.envs.render import new_figure, save_figure
from skyshield.evaluation.methods import method_key
from skyshield.io import atomic_write_text

FIGURE = "miss_distance_tail.png"


def _pct(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{100 * value:.{digits}f}"


def _interval(ci: Sequence[float] | None, scale: float = 100.0, digits: int = 2) -> str:
    if ci is None:
        return "–"
    return f"[{scale * ci[0]:.{digits}f}, {scale * ci[1]:.{digits}f}]"


def _tail(row: Mapping[str, Any]) -> str:
    if row["tail_conflict_rate"] is None:
        return "–"
    return (
        f"{_pct(row['tail_conflict_rate'], 3)} {_interval(row['tail_conflict_rate_ci'], digits=3)}"
    )


def _ratio(value: float | None, ci: Sequence[float] | None) -> str:
    if value is None or ci is None:
        return "–"
    return f"{value:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]"


def write_safety_page(
    safety: Mapping[str, Any], rows: Sequence[Mapping[str, Any]], out: str | Path
) -> list[Path]:
    """``out/safety.md`` and ``out/miss_distance_tail.png`` from a safety.json document and
    its encounter rows."""
    out = Path(out)
    figure = miss_distance_figure(rows, out / FIGURE)
    lines = [
        f"# Safety case: the `{safety['model']}` encounter model, `{safety['set']}` stream",
        "",
        f"{safety['encounters']} encounters per cell at most (seeds {safety['first_seed']} "
        f"onward; the table gives each cell's count). Conflict: any entry into an intruder's "
        "protection sphere, scored on the true world. Rates in %, with exact (Clopper–Pearson) "
        "95% intervals; risk ratios are paired (the same encounters), with log-scale 95% "
        "intervals for matched pairs; rewards with t-intervals. The tail estimate (a "
        "generalised Pareto fit to the smallest separations) is given where under 5% of at "
        "least 1000 encounters conflict; elsewhere the count resolves the rate. Observation "
        "attacks are "
        f"white-box at ε {safety['eps']:g} ({safety['pgd_steps']} PGD steps), the attacker "
        "outside the shield. "
        + (
            "No setting of any method or of the shield was chosen on this stream."
            if safety["set"] == "sealed"
            else "This is the tuning stream: settings may have been chosen on it."
        ),
        "",
    ]
    by_attack: dict[str, list[Mapping[str, Any]]] = {}
    for r in safety["rows"]:
        by_attack.setdefault(r["attack"], []).append(r)
    for attack, cell_rows in by_attack.items():
        lines += [
            f"## Attack: {attack}",
            "",
            "| method | encounters | conflicts | conflict rate % [95%] | tail estimate % [95%] "
            "| risk ratio vs unshielded | risk ratio vs planner | shield flew % of steps "
            "| escape % of steps | unassured % of steps | reward [95%] | goal % |",
            "|---|---:|---:|---|---|---|---|---:|---:|---:|---|---:|",
        ]
        for r in (r for r in cell_rows if r["intruder_class"] == "all"):
            reward_ci = r["reward_mean_ci"]
            lines.append(
                f"| {r['method']} | {r['encounters']} | {r['conflicts']} "
                f"| {_pct(r['conflict_rate'])} {_interval(r['conflict_rate_ci'])} "
                f"| {_tail(r)} "
                f"| {_ratio(r['risk_ratio_vs_unshielded'], r['risk_ratio_vs_unshielded_ci'])} "
                f"| {_ratio(r['risk_ratio_vs_planner'], r['risk_ratio_vs_planner_ci'])} "
                f"| {_pct(r['intervention_rate'], 1) if r['shield'] else '–'} "
                f"| {_pct(r.get('escape_rate', 0.0), 1) if r['shield'] else '–'} "
                f"| {_pct(r.get('unassured_rate', 0.0), 2) if r['shield'] else '–'} "
                f"| {r['reward_mean']:.1f} [{reward_ci[0]:.1f}, {reward_ci[1]:.1f}] "
                f"| {_pct(r['goal_rate'], 0)} |"
            )
        classes = sorted({r["intruder_class"] for r in cell_rows} - {"all"})
        lines += [
            "",
            "By intruder class (conflict rate % [95%]; risk ratio vs planner):",
            "",
            "| method | " + " | ".join(classes) + " |",
            "|---|" + "---|" * len(classes),
        ]
        methods = list(dict.fromkeys(r["method"] for r in cell_rows))
        for method in methods:
            cells = {r["intruder_class"]: r for r in cell_rows if r["method"] == method}
            parts = []
            for cls in classes:
                r = cells.get(cls)
                parts.append(
                    "–"
                    if r is None
                    else f"{_pct(r['conflict_rate'])} {_interval(r['conflict_rate_ci'])}; "
                    f"{_ratio(r['risk_ratio_vs_planner'], r['risk_ratio_vs_planner_ci'])}"
                )
            lines.append(f"| {method} | " + " | ".join(parts) + " |")
        lines.append("")
    lines += [
        "## Miss-distance tail",
        "",
        f"![the share of encounters whose smallest separation is below x]({FIGURE})",
        "",
        "The share of encounters whose smallest separation (distance to the nearest protection "
        "sphere) fell below x, on a log scale: the curve's value at 0 is the conflict rate; "
        "its slope toward 0 is what the tail estimate extrapolates where no conflict was seen.",
        "",
    ]
    page = atomic_write_text(out / "safety.md", "\n".join(lines))
    return [page, figure]


def miss_distance_figure(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """One panel per attack: the empirical share of encounters with a smallest separation
    below x, per method (log scale)."""
    attacks = list(dict.fromkeys(r["attack"] for r in rows))
    fig = new_figure((4.2 * max(len(attacks), 1), 4.0))
    axes = fig.subplots(1, max(len(attacks), 1), squeeze=False)[0]
    for ax, attack in zip(axes, attacks, strict=False):
        methods = list(dict.fromkeys(r["method"] for r in rows if r["attack"] == attack))
        for method in methods:
            sep = np.sort(
                [
                    r["min_separation"]
                    for r in rows
                    if r["attack"] == attack and r["method"] == method
                ]
            )
            share = np.arange(1, sep.size + 1) / sep.size
            key = method_key(method)
            style = "-" if key.shielded else ("--" if key.kind == "planner" else ":")
            ax.step(sep, share, where="post", linestyle=style, label=method)
        ax.set_yscale("log")
        ax.set_xlim(-1.0, 3.0)
        ax.axvline(0.0, color="grey", linewidth=0.8)
        ax.set_xlabel("smallest separation x (m)")
        ax.set_ylabel("share of encounters below x")
        ax.set_title(attack)
    axes[0].legend(fontsize=7, loc="lower right")
    return save_figure(fig, path)
