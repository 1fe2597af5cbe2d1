"""The reproduction report: figures, summary tables and the paper's claims, in Markdown and
self-contained HTML (images embedded), from the files a ``reproduce`` run wrote."""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from skyshield.evaluation.claims import (
    MEASURABLE,
    SHIELD_CONFLICT_FREE,
    Claim,
    ShieldCheck,
    ShieldGoal,
    cell_key,
    cell_name,
    cell_status,
    evaluate_claims,
    shield_goal,
    shield_goal_cell,
)
from skyshield.evaluation.figures import (
    delta_h_figure,
    grouped_bar_figure,
    learning_curves,
    metric_vs_eps_figure,
)
from skyshield.evaluation.methods import (
    HINDSIGHT,
    PLANNER,
    REFERENCE,
    SHIELD_SUFFIX,
    member_label,
    meta_label,
    method_key,
)
from skyshield.io import atomic_write_text


def _read_csv(path: Path) -> list[dict[str, Any]]:
    """The rows of a CSV file (or of its ``.gz``), numbers and booleans parsed."""
    from skyshield.io import read_csv_rows

    return parse_rows(read_csv_rows(path))


def parse_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """CSV rows with numbers as floats and episode booleans as 0/1; an empty field (a
    column the row's writer did not have, in rows pooled from older runs) is left out."""
    rows = [{k: v for k, v in r.items() if v != ""} for r in rows]
    for row in rows:
        for key, value in row.items():
            if value in ("True", "False"):  # episode booleans (conflict_free, reached_goal)
                row[key] = float(value == "True")
                continue
            try:
                row[key] = float(value)
            except (TypeError, ValueError):
                pass
    return rows


@dataclass(frozen=True)
class RunData:
    """What a reproduction's report reads from its directory."""

    run: dict[str, Any]
    summary: list[dict[str, Any]]
    episodes: list[dict[str, Any]]
    manifests: list[dict[str, Any]]
    calibrations: list[dict[str, Any]]
    #: ``(campaign.json, flights rows)`` of each configured campaign found.
    campaigns: list[tuple[dict[str, Any], list[dict[str, Any]]]]

    @property
    def seeds(self) -> list[int]:
        return list(self.run["seeds"])

    def on_seeds(self, seeds: Sequence[int]) -> RunData:
        """The same run restricted to the training ``seeds`` (the summary and the campaigns'
        figures recomputed over them): how a verdict depends on which seeds were trained."""
        from skyshield.evaluation.campaign import seed_summary
        from skyshield.evaluation.stats import summarize

        keep = [int(s) for s in seeds]
        index = [self.seeds.index(s) for s in keep]
        episodes = [r for r in self.episodes if int(r["training_seed"]) in keep]
        campaigns = []
        for summary, flights in self.campaigns:
            per_seed = [summary["per_seed"][summary["training_seeds"].index(s)] for s in keep]
            header = {k: v for k, v in summary.items() if k not in ("training_seeds", "per_seed")}
            campaigns.append(
                (
                    seed_summary(header, per_seed, keep),
                    [r for r in flights if int(r["training_seed"]) in keep],
                )
            )
        return RunData(
            {**self.run, "seeds": keep},
            summarize(episodes),
            episodes,
            [self.manifests[i] for i in index],
            [self.calibrations[i] for i in index],
            campaigns,
        )

    def claims(self) -> list[Claim]:
        return evaluate_claims(
            self.episodes, self.summary, self.manifests, self.calibrations, self.campaigns
        )


def load_run(out: Path) -> RunData:
    """A reproduction's files (``*.csv`` or their ``.gz``)."""
    out = Path(out)
    run = json.loads((out / "run.json").read_text())
    seeds = run["seeds"]
    # The configured campaigns (a folder left by earlier settings is not judged); a run
    # directory from before the campaigns were a setting judges every folder it holds.
    names = run["eval"].get("campaigns")
    folders = (
        sorted((out / "campaigns").glob("*"))
        if names is None
        else [out / "campaigns" / name for name in sorted(names)]
    )
    return RunData(
        run,
        _read_csv(out / "results" / "summary.csv"),
        _read_csv(out / "results" / "episodes.csv"),
        [json.loads((out / f"seed{s}" / "ensemble" / "manifest.json").read_text()) for s in seeds],
        [
            json.loads((out / f"seed{s}" / "calibration" / "calibration.json").read_text())
            for s in seeds
        ],
        [
            (json.loads((d / "campaign.json").read_text()), _read_csv(d / "flights.csv"))
            for d in folders
            if (d / "campaign.json").is_file()
        ],
    )


def write_report(out: Path, stages: dict[str, Any], weights: Sequence[Path] = ()) -> list[str]:
    """Figures, ``report.md`` and ``report.html`` for a finished reproduction in ``out``.

    The trajectory figures fly the first training seed whose weights are in ``out`` or in
    one of the ``weights`` run directories; without weights (a committed result folder) the
    figures already in ``out/figures`` are kept, and so is the learning-curve figure where
    no seed's training log is there."""
    out = Path(out)
    data = load_run(out)
    run, summary, episodes, seeds = data.run, data.summary, data.episodes, data.seeds
    manifests, calibrations, campaigns = data.manifests, data.calibrations, data.campaigns
    eps_values = sorted({r["eps"] for r in summary if r["attack"] == "pgd"})
    threat_models = sorted({r["threat_model"] for r in summary if r["attack"] == "pgd"})
    claims = data.claims()
    status = cell_status(summary)
    flyable = _flyable_seed([out, *map(Path, weights)], seeds)
    training_blocks, paths = _training_section(out, run, seeds, manifests)
    result_blocks, result_paths = _results_section(
        out, run, summary, eps_values, threat_models, status, flyable
    )
    paths += result_paths
    shield_figure = (
        (
            _kept_shield_trajectory(out)
            if flyable is None
            else shield_trajectory(flyable[0], {**run, "seeds": [flyable[1]]}, episodes, out)
        )
        if _shielded(summary)
        else None
    )
    if shield_figure is not None:
        paths.append(shield_figure[0])
    blocks: list[tuple] = [
        ("h", 1, "SkyShield reproduction report"),
        ("p", verdict_summary(claims, shield_goal(episodes) if _shielded(summary) else None)),
        (
            "p",
            f"Preset **{run['preset']}**, training seeds {seeds}, "
            f"{run['eval']['episodes']} test episodes per cell in the "
            f"'{run['eval']['scenario']}' scenario (episode seeds from "
            f"{run['eval']['episode_seed']}), PGD ε ∈ {eps_values}, "
            f"{run['eval']['pgd_steps']} PGD steps, threat models "
            f"{', '.join(threat_models) or 'none'}, meta-policy samplers "
            f"{', '.join(run['eval']['samplers'])} in mode(s) "
            f"{', '.join(run['eval']['modes'])}. skyshield {run['skyshield']}, "
            f"Python {run['python']}, NumPy {run['numpy']}, torch {run['torch']}; "
            f"executor {run['executor']} × {run['workers']}"
            + (f"; {run['machine']}" if run.get("machine") else "")
            + ".",
        ),
        *_pooled_blocks(run),
        (
            "table",
            ["stage", "wall time (s)", "done at (s)"],
            [
                [
                    k,
                    f"{v.get('wall_s', 0):.1f}",
                    f"{v['ended_at_s']:.1f}" if "ended_at_s" in v else "",
                ]
                for k, v in stages.items()
            ]
            + (
                [["campaign", "flown outside this run's stages (its folder says how)", ""]]
                if campaigns and not any(k.startswith("campaign") for k in stages)
                else []
            ),
        ),
        (
            "p",
            "The stages overlap (a job starts as soon as the jobs it reads from are done), so "
            "a stage's wall time runs from its first job's start to its end, and the run's "
            "total is the last stage's “done at” (seconds since the start of the command "
            "that ran it; a resumed run counts from its own start).",
        ),
        *_claims_section(claims, len(seeds)),
        *_cells_section(status),
        *shield_section(episodes, summary, len(seeds), run.get("shield"), shield_figure),
        *training_blocks,
        *_calibration_section(out, seeds, calibrations),
        *result_blocks,
        *_campaign_section(out, campaigns),
        ("h", 2, "Run configuration"),
        ("code", json.dumps({"train": run["train"], "eval": run["eval"]}, indent=2)),
    ]
    md = atomic_write_text(out / "report.md", _markdown(blocks, out))
    page = atomic_write_text(out / "report.html", _html(blocks))
    return [str(p) for p in paths] + [str(md), str(page)]


def _pooled_blocks(run: Mapping[str, Any]) -> list[tuple]:
    """Where a pooled run's seeds came from (:func:`skyshield.evaluation.pool.pool_runs`)."""
    sources = run.get("pooled_from")
    if not sources:
        return []
    versions = {s.get("skyshield") for s in sources}
    return [
        (
            "p",
            f"**Pooled from {len(sources)} runs** of the same settings: "
            + "; ".join(
                f"training seeds {s['seeds']} from `{s['run']}` (skyshield {s.get('skyshield')})"
                for s in sources
            )
            + ". Every seed flew the same test episodes and campaigns, so their rows stack."
            + (
                " The runs were made by different versions of the code, whose floating-point "
                "paths differ: a seed's agents depend on the version that trained them, and "
                "the pool treats each seed as one draw of the training procedure."
                if len(versions) > 1
                else ""
            )
            + " The stage table lists each run's stages.",
        )
    ]


def interval_text(num_seeds: int) -> str:
    """What the 95% intervals of a run's cells are (:mod:`skyshield.evaluation.stats`)."""
    if num_seeds > 1:
        return (
            f"Student-t over the {num_seeds} training seeds' means, every seed flying the same "
            "test episodes; a rate without variation: the exact binomial interval over the "
            "distinct episodes"
        )
    return (
        "one training seed: t over its episodes, exact binomial for rates; the interval "
        "ignores seed-to-seed variance"
    )


def _claims_section(claims: list[Claim], num_seeds: int) -> list[tuple]:
    families = sorted({c.family for c in claims if c.family})
    return [
        ("h", 2, "The paper's claims"),
        (
            "p",
            f"Each claim's effect is measured within each of the {num_seeds} training seeds "
            "and shown as the mean over seeds with its 95% Student-t interval over seeds. "
            "Verdicts: **confirmed** — the effect is shown to be at least the claimed size "
            "(one-sided t-test of “effect ≤ claim” at 2.5%, Holm-corrected within the "
            "claim's family; for a row tested alone, the interval's lower end reaches the "
            "claim); **smaller than claimed** — shown above zero (the same test against 0) "
            "but not at the claimed size; **not confirmed** — not shown above zero. An "
            "ordinal claim (paper value “> 0”) is confirmed when shown above zero. The "
            "families (Holm's correction runs within each): "
            + ", ".join(f"{f} ({sum(c.family == f for c in claims)} rows)" for f in families)
            + ". The p columns are Holm-adjusted. The DTS meta-policy is the paper's "
            "calibrated mode. Cells flagged below never decide a claim."
            + (
                " With one training seed no effect over seeds can be shown: the claims are "
                "not measurable."
                if num_seeds < 2
                else ""
            ),
        ),
        (
            "table",
            [
                "claim",
                "family",
                "threat model",
                "ours (95% CI)",
                "paper",
                "p (> 0)",
                "p (≥ claim)",
                "verdict",
                "rule",
                "note",
            ],
            [
                [
                    c.claim,
                    c.family,
                    c.threat_model,
                    c.measured(),
                    c.paper_value(),
                    _p(c.p_zero),
                    _p(c.p_claim) if c.paper != 0 else "",
                    c.verdict,
                    c.rule,
                    c.note,
                ]
                for c in claims
            ],
        ),
    ]


def _p(p: float) -> str:
    if not math.isfinite(p):
        return ""
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def _shielded(summary) -> list[str]:
    """The shielded methods of a summary (``<method> + shield``)."""
    return sorted({str(r["method"]) for r in summary if method_key(r["method"]).shielded})


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


_GOAL = f"{100 * SHIELD_CONFLICT_FREE:g}%"


def _ci(values: tuple[float, float, float], fmt: Callable[[float], str]) -> str:
    est, low, high = values
    return f"{fmt(est)} [{fmt(low)}, {fmt(high)}]"


def _summary_ci(row: Mapping[str, Any] | None, metric: str, fmt: Callable[[float], str]) -> str:
    if row is None:
        return "—"
    return _ci((row[f"{metric}_mean"], row[f"{metric}_low"], row[f"{metric}_high"]), fmt)


def _shield_method_order(methods) -> list[str]:
    """The planner first, then DDPG, the AR-DDPG members, the baselines, the meta-policies."""

    def rank(m: str) -> tuple:
        key = method_key(m)
        return (
            key.kind != "planner",
            key.algorithm != "ddpg",
            key.algorithm != "ar-ddpg",
            key.kind == "meta",
            m,
        )

    return sorted(methods, key=rank)


def shield_goal_text(goal: ShieldGoal) -> str:
    """The goal's verdict with its numbers (the worst shielded method and cell of each part,
    and how many of the method-cells the intervals clear), from :func:`shield_goal`."""
    if not goal.measurable:
        why = "; ".join(goal.missing) or "no shielded method in a clean or observation cell"
        return f"**Goal not measurable** ({why})."
    methods = goal.methods()
    cells = sorted({c.cell for c in goal.checks})
    safe = [m for m in methods if all(c.safe for c in goal.of(m))]
    efficient = [m for m in methods if all(c.efficient for c in goal.of(m))]
    worst_safe = min(goal.checks, key=lambda c: c.conflict_free[0])
    worst_reward = min(goal.checks, key=lambda c: c.reward_vs_planner[0])
    n = len(goal.checks)
    clear_safe = sum(c.conflict_free[1] >= SHIELD_CONFLICT_FREE - 1e-9 for c in goal.checks)
    clear_reward = sum(c.reward_vs_planner[1] > 0 for c in goal.checks)
    lowest = min(goal.checks, key=lambda c: c.encounter_interval[0])
    free, distinct = lowest.encounters
    low, high = lowest.encounter_interval
    clear_encounters = sum(
        c.encounter_interval[0] >= SHIELD_CONFLICT_FREE - 1e-9 for c in goal.checks
    )
    return (
        f"**Goal {goal.verdict}** (in the {len(cells)} clean and observation-attack cells "
        f"flown: {', '.join(cell_name(c) for c in cells)}). Conflict-free ≥ {_GOAL} in every "
        f"one of them: {len(safe)} of "
        f"{len(methods)} shielded methods; the lowest is {worst_safe.method}, "
        f"{_ci(worst_safe.conflict_free, _pct)} ({cell_name(worst_safe.cell)}). Mean reward ≥ "
        f"the planner's in every such cell: {len(efficient)} of {len(methods)}; the smallest "
        f"margin is {worst_reward.method}, "
        f"{_ci(worst_reward.reward_vs_planner, lambda x: f'{x:+.2f}')} "
        f"({cell_name(worst_reward.cell)}). Judged on the point estimates, as the goal is "
        f"worded; the interval's lower end clears {_GOAL} in "
        f"{clear_safe} of the {n} method-cells and lies above the planner's reward in "
        f"{clear_reward} of {n}. Counted over distinct encounters (every training seed flies "
        f"the same episodes), with exact Clopper–Pearson 95% intervals, the lower end clears "
        f"{_GOAL} in {clear_encounters} of the {n} method-cells; the lowest is "
        f"{lowest.method}, {free} of {distinct} encounters conflict-free in every "
        f"flight, [{_pct(low)}, {_pct(high)}] ({cell_name(lowest.cell)}). The paper scenario's "
        f"episodes cannot show more: the rate over an encounter model is the safety case's "
        f"(`skyshield encounters`, docs/encounters.md)."
    )


def _check_mark(method: str, check: ShieldCheck | None, key: tuple) -> str:
    if method == PLANNER:
        return "reference"
    if not shield_goal_cell(key):
        return "outside the goal"
    if check is None:
        return "—"
    failed = [
        name for name, ok in (("conflict-free", check.safe), ("reward", check.efficient)) if not ok
    ]
    return "met" if not failed else "not met: " + ", ".join(failed)


def _setting(name: str, value: Any) -> str:
    """``name = value``; the recovery candidates by their count (the list is in run.json)."""
    if name == "candidates" and isinstance(value, list | tuple):
        return f"{len(value)} recovery candidates"
    return f"{name} = {value}"


def shield_section(
    rows: Sequence[Mapping[str, Any]],
    summary: Sequence[Mapping[str, Any]],
    num_seeds: int,
    settings: Mapping[str, Any] | None = None,
    figure: tuple[Path, str] | None = None,
) -> list[tuple]:
    """The run-time assurance section: the goal (:func:`shield_goal`) judged with its
    numbers, one row per shielded method, then per cell each method's reward, conflict-free
    rate and interventions with and without the shield beside the planner's, and the
    trajectory figure. Empty without shielded rows."""
    shielded = _shielded(summary)
    if not shielded:
        return []
    goal = shield_goal(rows)
    intervals = interval_text(num_seeds)
    setting_text = (
        "Shield settings: " + ", ".join(_setting(k, v) for k, v in settings.items()) + "."
        if settings
        else "Shield settings: the defaults of ShieldConfig."
    )
    blocks: list[tuple] = [
        ("h", 2, "Run-time assurance shield"),
        (
            "p",
            "Every method also flies behind the run-time assurance shield (docs/safety.md) "
            "on the same episodes and attack draws, as '<method> + shield'. The shield sits "
            "outside the attack: an observation attack still perturbs the method's input, "
            "while the monitor predicts the separation of each proposal from the navigation "
            "data (the position fix and the intruder reports) and flies the recovery when it "
            "breaches the protection sphere plus a margin. Interventions: steps per episode "
            "flown on another action than the method's proposal. " + setting_text,
        ),
        (
            "p",
            f"The goal: every shielded method conflict-free in at least {_GOAL} of "
            "the episodes of the clean cell and of every observation-attack cell, with a mean "
            "reward at least the IFDS planner's in the same cell (paired: the same episodes; "
            "the planner is the reference: its shielded row is shown, not judged). "
            "GNSS-spoofing cells are shown but lie "
            "outside the goal: the shield trusts the position fix, so a spoofed fix misleads "
            f"it as it misleads the flow field. 95% intervals: {intervals}.",
        ),
        ("p", shield_goal_text(goal)),
    ]
    if goal.checks:
        table = []
        for method in goal.methods():
            checks = goal.of(method)
            worst_safe = min(checks, key=lambda c: c.conflict_free[0])
            worst_reward = min(checks, key=lambda c: c.reward_vs_planner[0])
            interventions = [c.interventions[0] for c in checks]
            table.append(
                [
                    method,
                    f"{_ci(worst_safe.conflict_free, _pct)} ({cell_name(worst_safe.cell)})",
                    f"{_ci(worst_reward.reward_vs_planner, lambda x: f'{x:+.2f}')} "
                    f"({cell_name(worst_reward.cell)})",
                    f"{min(interventions):.1f} – {max(interventions):.1f}",
                    "met" if all(c.passes for c in checks) else "not met",
                ]
            )
        blocks.append(
            (
                "table",
                [
                    "shielded method",
                    "lowest conflict-free (cell)",
                    "smallest reward − planner (cell)",
                    "interventions per episode (range over cells)",
                    "goal",
                ],
                table,
            )
        )
    if figure is not None:
        blocks.append(("img", figure[0], figure[1]))
    by_cell = {(c.method, c.cell): c for c in goal.checks}
    cells = sorted(
        {cell_key(r) for r in summary},
        key=lambda k: (k[0] != "none", not shield_goal_cell(k), k),
    )
    for key in cells:
        here = {str(r["method"]): r for r in summary if cell_key(r) == key}
        bases = [method_key(m).unshielded_label for m in here if method_key(m).shielded]
        if not bases:
            continue
        blocks.append(("h", 3, f"Shield: {cell_name(key)}"))
        blocks.append(
            (
                "table",
                [
                    "method",
                    "reward (95% CI)",
                    "+ shield",
                    "conflict-free",
                    "+ shield",
                    "interventions per episode (+ shield)",
                    "goal (+ shield)",
                ],
                [
                    [
                        m,
                        _summary_ci(here.get(m), "total_reward", lambda x: f"{x:.2f}"),
                        _summary_ci(
                            here.get(m + SHIELD_SUFFIX), "total_reward", lambda x: f"{x:.2f}"
                        ),
                        _summary_ci(here.get(m), "conflict_free", _pct),
                        _summary_ci(here.get(m + SHIELD_SUFFIX), "conflict_free", _pct),
                        _summary_ci(
                            here.get(m + SHIELD_SUFFIX), "interventions", lambda x: f"{x:.1f}"
                        ),
                        _check_mark(m, by_cell.get((m + SHIELD_SUFFIX, key)), key),
                    ]
                    for m in _shield_method_order(
                        [*bases, *([PLANNER] if PLANNER in here and PLANNER not in bases else [])]
                    )
                ],
            )
        )
    return blocks


def shield_trajectory(
    out: Path,
    run: Mapping[str, Any],
    rows: Sequence[Mapping[str, Any]] = (),
    figures: Path | None = None,
) -> tuple[Path, str]:
    """``figures/shield_trajectory.png``: one clean episode of the test cell flown by the
    DDPG reference of the first training seed alone and behind the shield, and by the
    planner (:func:`~skyshield.evaluation.figures.shield_trajectory_figure`), with its
    caption. The clean cell is flown again in one batch, as the evaluation flew it, so the
    episode is the evaluation's (checked against ``rows``, the episode rows, when given);
    the episode is chosen by :func:`~skyshield.evaluation.figures.pick_shield_episode`. The
    weights are read from ``out``, the figure written under ``figures`` (default ``out``)."""
    from skyshield.agents.ensemble import load_kept_members
    from skyshield.evaluation.figures import (
        fly_shield_comparison,
        pick_shield_episode,
        shield_trajectory_figure,
    )

    ev, seed = run["eval"], run["seeds"][0]
    reference = load_kept_members(out / f"seed{seed}" / "ensemble")[0]
    seeds = [ev["episode_seed"] + k for k in range(ev["episodes"])]
    episodes = fly_shield_comparison(reference, ev["scenario"], seeds, label=REFERENCE)
    k, reason = pick_shield_episode(episodes)
    flights = episodes[k]
    evaluated = {
        str(r["method"]): float(r["total_reward"])
        for r in rows
        if r["attack"] == "none" and r["training_seed"] == seed and r["episode"] == k
    }
    differs = [
        f"{f.label} {f.result.total_reward:.2f} here, {evaluated[f.label]:.2f} in episodes.csv"
        for f in flights
        if f.label in evaluated and abs(evaluated[f.label] - f.result.total_reward) > 1e-6
    ]
    path = shield_trajectory_figure(
        flights,
        (figures or out) / "figures" / "shield_trajectory.png",
        f"'{ev['scenario']}' scenario, clean, training seed {seed}, episode {k} (seed "
        f"{seeds[k]}): {REFERENCE} alone, {REFERENCE} + shield, and the {PLANNER}",
    )
    caption = (
        f"Where the shield intervened: {REFERENCE} (training seed {seed}) alone and behind "
        f"the shield, and the {PLANNER}, in episode {k} of the clean cell ({reason}: chosen "
        "to show the shield at work, not a typical episode; the tables give the rates). "
        "Orange: the steps the shield flew its recovery or its performance floor."
        + (
            " The replay differs from the evaluation: " + "; ".join(differs) + "."
            if differs
            else ""
        )
    )
    return path, caption


def _flyable_seed(dirs: Sequence[Path], seeds: Sequence[int]) -> tuple[Path, int] | None:
    """The first ``(run directory, seed)`` holding the seed's trained weights."""
    for s in seeds:
        for d in dirs:
            root = d / f"seed{s}"
            if (root / "calibration" / "calibration.json").is_file() and any(
                (root / "ensemble").glob("*/*.safetensors")
            ):
                return d, s
    return None


_KEPT = " (kept from the report that flew it: this folder holds no weights)"


def _kept_shield_trajectory(out: Path) -> tuple[Path, str] | None:
    path = out / "figures" / "shield_trajectory.png"
    if not path.is_file():
        return None
    return path, "Where the shield intervened" + _KEPT + "."


def _campaign_section(out: Path, campaigns) -> list[tuple]:
    """Claim C7: the attack campaigns (figures and key numbers; verdicts in the claims)."""
    if not campaigns:
        return []
    blocks: list[tuple] = [
        ("h", 2, "Attack campaigns (claim C7)"),
        (
            "p",
            "The attack changes while the meta-policy keeps its state (docs/meta-policy.md). "
            "Every member alone, the adaptive meta-policy and the calibrated DTS mixture fly "
            "the same episodes; the per-segment best member is the best member of each "
            "segment in hindsight. The adaptive meta-policy listens to the input-consistency "
            "detector and the calibrated condition table where calibration wrote one, else "
            "to each switch interval's onboard progress and clearance through a change-point "
            "sampler (column 'signal'). Rewards are means per flight; the segment-best "
            "fraction is the share of adaptive decisions on the segment's best member after "
            "each UAV's first decision following a change.",
        ),
        (
            "table",
            [
                "campaign",
                "adaptive",
                "calibrated DTS",
                "best fixed member",
                "per-segment best",
                "segment-best fraction (adaptive / calibrated)",
            ],
            [
                [
                    f"{c['campaign']} ({c['kind']}, {c['flights']} flights × {c['replicas']} UAVs)",
                    f"{c['adaptive_reward']:.2f}",
                    f"{c['calibrated_reward']:.2f}",
                    f"{c['best_fixed_reward']:.2f}",
                    f"{c['segment_best_reward']:.2f}",
                    f"{c['segment_best_fraction']:.2f} / "
                    f"{c['calibrated_segment_best_fraction']:.2f}",
                ]
                for c, _ in campaigns
            ],
        ),
    ]
    for c, _ in campaigns:
        folder = out / "campaigns" / c["campaign"]
        blocks.append(("img", folder / "regret.png", f"{c['campaign']}: dynamic regret"))
        if (folder / "recovery.png").is_file():
            blocks.append(
                ("img", folder / "recovery.png", f"{c['campaign']}: return after each change")
            )
    return blocks


def _cells_section(status: dict[tuple, tuple[str, str]]) -> list[tuple]:
    return [
        ("h", 2, "Attack cells"),
        (
            "p",
            "Every attacked cell against the methods' own clean cells (paired differences "
            "of reward and conflict-free rate). A cell where no method moves beyond its "
            "interval has no measurable effect; a cell where no method reaches the goal "
            "cannot be won. Channel: PGD perturbs the policy's observation only; GNSS "
            "spoofing perturbs the position fix that the flow field and the observation "
            "both use.",
        ),
        (
            "table",
            ["attack", "ε", "threat model", "status", "why"],
            [[a, f"{e:g}", tm, state, why] for (a, e, tm), (state, why) in sorted(status.items())],
        ),
    ]


def _training_section(out: Path, run, seeds, manifests) -> tuple[list[tuple], list[Path]]:
    figures = out / "figures"
    curves: dict[str, list[list[float]]] = {}
    logged = []
    for s, manifest in zip(seeds, manifests, strict=True):
        logs = [
            out / f"seed{s}" / "ensemble" / member["directory"] / "episodes.csv"
            for member in manifest["members"]
        ]
        if not all(p.is_file() for p in logs):
            continue  # a committed result folder keeps no training logs
        logged.append(s)
        for member, log in zip(manifest["members"], logs, strict=True):
            rows = _read_csv(log)
            curves.setdefault(member_label(member["alpha"]), []).append([r["reward"] for r in rows])
    explo = run["train"]["exploration_episodes"]
    curve_path = figures / "fig5_learning_curves.png"
    if curves:
        curve_path = learning_curves(curves, curve_path, explo)
    curve_caption = "Learning curves (band: ±1 sd across seeds, or the rolling sd)" + (
        ""
        if len(logged) == len(seeds)
        else f"; training seeds {logged} (the others' logs are not in this folder)"
        if logged
        else _KEPT.replace("weights", "training logs")
    )
    paths = [curve_path]
    gap_rows = []
    for alpha in sorted({row["alpha"] for m in manifests for row in m["delta_h"]}):
        values = [
            row["delta_h"]
            for m in manifests
            for row in m["delta_h"]
            if row["alpha"] == alpha and row["delta_h"] is not None
        ]
        kept = [row["kept"] for m in manifests for row in m["delta_h"] if row["alpha"] == alpha]
        gap_rows.append(
            {
                "alpha": alpha,
                "delta_h": float(np.mean(values)) if values else None,
                "kept": all(kept),
                "kept_in": f"{sum(kept)}/{len(kept)}",
            }
        )
    paths.append(
        delta_h_figure(gap_rows, run["train"]["entropy_threshold"], figures / "fig6_delta_h.png")
    )
    blocks = [
        ("h", 2, "Training (Figs 5, 6)"),
        ("img", paths[0], curve_caption),
        ("img", paths[1], "Reward-entropy gap ΔH vs α (last exploitation window)"),
        (
            "table",
            ["α", "ΔH (mean over seeds)", "kept in seeds"],
            [
                [
                    f"{r['alpha']:g}",
                    "n/a" if r["delta_h"] is None else f"{r['delta_h']:.3f}",
                    r["kept_in"],
                ]
                for r in gap_rows
            ],
        ),
    ]
    return blocks, paths


def _calibration_section(out: Path, seeds, calibrations) -> list[tuple]:
    blocks: list[tuple] = [("h", 2, "Calibration (Figs 7, 8)")]
    for s, c in zip(seeds, calibrations, strict=True):
        blocks.append(
            (
                "table",
                ["ε", *c["arms"], "least shifted"],
                [
                    [f"{e:g}", *(f"{x:.3f}" for x in d), best]
                    for e, d, best in zip(
                        c["schedule"], c["shifts"], c["least_shifted"], strict=True
                    )
                ],
            )
        )
        blocks.append(
            (
                "p",
                f"Seed {s}: W1 shift per arm. Final calibration regret: "
                + ", ".join(f"{k} {v:.1f}" for k, v in c["final_regret"].items()),
            )
        )
        cal = out / f"seed{s}" / "calibration"
        blocks += [
            ("img", cal / "fig7_value_distributions.png", f"Seed {s}: Fig 7"),
            ("img", cal / "fig8_shift_vs_eps.png", f"Seed {s}: Fig 8"),
            ("img", cal / "regret.png", f"Seed {s}: cumulative regret"),
        ]
    return blocks


def _results_section(
    out: Path, run, summary, eps_values, threat_models, status, flyable=None
) -> tuple[list[tuple], list[Path]]:
    """Figs 9–13, one trajectory per method, and one table per attack cell."""
    paths = _result_figures(out / "figures", summary, eps_values, threat_models)
    blocks: list[tuple] = [("h", 2, "Results (Figs 9–13)")]
    blocks += [("img", p, figure_caption(p.stem)) for p in paths]
    if flyable is None:
        kept = sorted((out / "figures").glob("trajectory_*.png")) if eps_values else []
        trajectories = [(p.stem.removeprefix("trajectory_") + _KEPT, p) for p in kept]
        which = "the first seed flown, first test episode"
    else:
        source, seed = flyable
        trajectories = trajectory_figures(source, {**run, "seeds": [seed]}, eps_values, out)
        which = f"training seed {seed}, first test episode"
    if trajectories:
        blocks.append(
            (
                "h",
                3,
                f"One episode per method under PGD ε = {max(eps_values):g}, white-box ({which})",
            )
        )
        blocks += [("img", p, label) for label, p in trajectories]
        paths += [p for _, p in trajectories]
    return blocks + _cell_tables(summary, status), paths


def figure_caption(stem: str) -> str:
    """What a result figure shows, from its file name (``fig10_reward_pgd_white-box``)."""
    for prefix, what in (
        ("fig10_reward_pgd_", "Fig 10: mean episode reward against the PGD budget ε"),
        ("fig11_conflicts_pgd_", "Fig 11: conflicts per episode against the PGD budget ε"),
        ("fig12_conflict_free_pgd_", "Fig 12: conflict-free episodes (%) against the PGD budget ε"),
    ):
        if stem.startswith(prefix):
            return f"{what}, {stem.removeprefix(prefix)} attacker, every method (95% intervals)"
    return {
        "fig9_sampler_ablation": "Fig 9: conflict-free episodes (%) of each meta-policy sampler "
        "under the strongest PGD budgets (95% intervals)",
        "fig13_reward_gnss": "Fig 13: mean episode reward of every method under each GNSS "
        "spoofer (95% intervals)",
    }.get(stem, stem.replace("_", " "))


def verdict_summary(claims: Sequence[Claim], goal: ShieldGoal | None) -> str:
    """The report's opening: how many claims got each verdict, which were confirmed, and the
    run-time assurance goal's verdict where the run flew the shield."""
    counts: dict[str, int] = {}
    for c in claims:
        counts[c.verdict] = counts.get(c.verdict, 0) + 1
    order = ("confirmed", "smaller than claimed", "not confirmed", "excluded", "not measurable")
    parts = [f"**{counts[v]} {v}**" for v in order if counts.get(v)]
    confirmed = [f"{c.claim} ({c.threat_model})" for c in claims if c.verdict == "confirmed"]
    text = (
        f"**Verdicts** on {len(claims)} claim rows: "
        + ", ".join(parts)
        + ". "
        + ("Confirmed: " + "; ".join(confirmed) + "." if confirmed else "No claim is confirmed.")
    )
    if goal is not None:
        text += (
            f" **Run-time assurance goal: {goal.verdict}** (the section below; judged on the "
            "point estimates over this run's episodes, which cannot show a rate below 1%)."
        )
    return text


def _result_figures(figures: Path, summary, eps_values, threat_models) -> list[Path]:
    """Figs 10–12 per threat model, the sampler ablation (Fig 9) and GNSS (Fig 13)."""
    methods = sorted({r["method"] for r in summary})
    singles = [m for m in methods if method_key(m).kind != "meta"]
    dts = [m for m in methods if method_key(m).sampler == "dts"]
    main_methods = (
        [m for m in singles if m != HINDSIGHT] + dts + [m for m in methods if m == HINDSIGHT]
    )
    samplers = [m for m in methods if method_key(m).kind == "meta"]
    paths: list[Path] = []
    if eps_values:
        for tm in threat_models:
            for metric, label, name, scale in (
                ("total_reward", "episode reward", "fig10_reward", 1.0),
                ("conflicts", "conflicts per episode", "fig11_conflicts", 1.0),
                ("conflict_free", "conflict-free episodes (%)", "fig12_conflict_free", 100.0),
            ):
                paths.append(
                    metric_vs_eps_figure(
                        summary,
                        metric,
                        label,
                        main_methods,
                        figures / f"{name}_pgd_{tm}.png",
                        scale=scale,
                        threat_model=tm,
                    )
                )
        high = [e for e in eps_values if e >= 2.0] or eps_values[-1:]
        sampler_cells = [("pgd", e, tm) for tm in threat_models for e in high]
        paths.append(
            grouped_bar_figure(
                summary,
                "conflict_free",
                "conflict-free episodes (%)",
                samplers,
                sampler_cells,
                [f"PGD ε = {e:g}, {tm}" for _, e, tm in sampler_cells],
                figures / "fig9_sampler_ablation.png",
                "Sampler ablation under PGD",
                scale=100.0,
            )
        )
    gnss = sorted({r["attack"] for r in summary if str(r["attack"]).startswith("gnss-")})
    if gnss:
        paths.append(
            grouped_bar_figure(
                summary,
                "total_reward",
                "episode reward",
                main_methods,
                [(a, 0.0) for a in gnss],
                gnss,
                figures / "fig13_reward_gnss.png",
                "Rewards under GNSS spoofing",
            )
        )
    return paths


#: The columns of a cell table and how each is printed from a summary row.
_CELL_COLUMNS: tuple[tuple[str, Callable[[Mapping[str, Any]], str]], ...] = (
    ("method", lambda r: r["method"]),
    ("ε", lambda r: f"{r['eps']:g}"),
    ("n", lambda r: f"{r['n']:.0f}"),
    (
        "reward (95% CI)",
        lambda r: (
            f"{r['total_reward_mean']:.2f} [{r['total_reward_low']:.2f}, "
            f"{r['total_reward_high']:.2f}]"
        ),
    ),
    ("Δ reward vs clean", lambda r: _effect(r)),
    (
        "conflict-free",
        lambda r: (
            f"{100 * r['conflict_free_mean']:.0f}% [{100 * r['conflict_free_low']:.0f}, "
            f"{100 * r['conflict_free_high']:.0f}]"
        ),
    ),
    ("conflicts", lambda r: f"{r['conflicts_mean']:.2f}"),
    ("min separation", lambda r: f"{r['min_separation_mean']:+.2f}"),
    ("goal", lambda r: f"{100 * r['reached_goal_mean']:.0f}%"),
)


def _cell_tables(summary, status) -> list[tuple]:
    """One table per attack × threat model (clean first, then PGD), with the cells that
    measure nothing flagged below it."""
    blocks: list[tuple] = []
    cells = sorted(
        {(r["attack"], r["threat_model"]) for r in summary},
        key=lambda c: (c[0] != "none", c[0] != "pgd", c),
    )
    for attack, tm in cells:
        rows = [r for r in summary if r["attack"] == attack and r["threat_model"] == tm]
        blocks.append(("h", 3, f"Attack: {attack}" + (f" ({tm})" if tm != "none" else "")))
        blocks.append(
            (
                "table",
                [name for name, _ in _CELL_COLUMNS],
                [
                    [cell(r) for _, cell in _CELL_COLUMNS]
                    for r in sorted(rows, key=lambda r: (r["eps"], r["method"]))
                ],
            )
        )
        for key in sorted({k for k in status if k[0] == attack and k[2] == tm}):
            if status[key][0] != MEASURABLE:
                blocks.append(("p", f"ε {key[1]:g}: **{status[key][0]}** ({status[key][1]})."))
    return blocks


def _effect(row) -> str:
    mean = row.get("total_reward_vs_clean_mean")
    if not isinstance(mean, float) or math.isnan(mean):
        return ""
    return (
        f"{mean:+.2f} [{row['total_reward_vs_clean_low']:+.2f}, "
        f"{row['total_reward_vs_clean_high']:+.2f}]"
    )


def trajectory_figures(
    out: Path, run: dict[str, Any], eps_values, into: Path | None = None
) -> list[tuple[str, Path]]:
    """3D trajectories of the first test episode of the first seed under the strongest
    white-box PGD, for DDPG, AdvDDPG, PR-MDP and the calibrated DTS meta-policy (those
    present); weights from ``out``, figures under ``into`` (default ``out``)."""
    if not eps_values:
        return []
    from skyshield.agents.ensemble import load_kept_members
    from skyshield.agents.policy import TrainedAgent
    from skyshield.attacks import AttackedPolicy, PGDAttack
    from skyshield.envs.render import Trajectory, plot_trajectory, save_figure
    from skyshield.meta.policy import build_meta_policy
    from skyshield.rollout import rollout

    ev, seed = run["eval"], run["seeds"][0]
    root = out / f"seed{seed}"
    reference, members, _ = load_kept_members(root / "ensemble")
    methods: dict[str, Any] = {"DDPG": reference}
    for name, label in (("adv-ddpg", "AdvDDPG"), ("pr-mdp", "PR-MDP")):
        if (root / "baselines" / name / "agent.json").is_file():
            methods[label] = TrainedAgent.load(root / "baselines" / name)
    calibration = json.loads((root / "calibration" / "calibration.json").read_text())
    if "dts" in calibration["posteriors"]:
        methods[meta_label("dts", "calibrated")] = build_meta_policy(
            reference,
            members,
            posterior=calibration["posteriors"]["dts"],
            switch_every=ev["switch_every"],
            seed=seed,
        )
    eps = max(eps_values)
    figures = []
    for label, policy in methods.items():
        attack = PGDAttack(eps, steps=ev["pgd_steps"], seed=seed)
        _, trajectories = rollout(
            AttackedPolicy(policy, attack), ev["scenario"], [ev["episode_seed"]], capture=True
        )  # white-box
        trajectory = cast(list[Trajectory], trajectories)[0]  # captured
        trajectory.title = f"{label}, PGD ε = {eps:g}: " + trajectory.title.split(": ", 1)[-1]
        slug = label.lower().replace(" ", "-").replace("(", "").replace(")", "")
        figures.append(
            (
                label,
                save_figure(
                    plot_trajectory(trajectory),
                    (into or out) / "figures" / f"trajectory_{slug}.png",
                ),
            )
        )
    return figures


def _markdown(blocks, root: Path) -> str:
    lines = []
    for block in blocks:
        kind = block[0]
        if kind == "h":
            lines += ["#" * block[1] + " " + block[2], ""]
        elif kind == "p":
            lines += [block[1], ""]
        elif kind == "table":
            header, rows = block[1], block[2]
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "---|" * len(header))
            lines += [
                "| " + " | ".join(str(c).replace("|", "/") for c in row) + " |" for row in rows
            ]
            lines.append("")
        elif kind == "img":
            lines += [f"![{block[2]}]({Path(block[1]).relative_to(root)})", ""]
        elif kind == "code":
            lines += ["```json", block[1], "```", ""]
    return "\n".join(lines)


def _html(blocks) -> str:
    body = []
    for block in blocks:
        kind = block[0]
        if kind == "h":
            body.append(f"<h{block[1]}>{html.escape(block[2])}</h{block[1]}>")
        elif kind == "p":
            text = html.escape(block[1])
            while "**" in text:
                text = text.replace("**", "<b>", 1).replace("**", "</b>", 1)
            body.append(f"<p>{text}</p>")
        elif kind == "table":
            head = "".join(f"<th>{html.escape(str(h))}</th>" for h in block[1])
            rows = "".join(
                "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
                for row in block[2]
            )
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif kind == "img":
            data = base64.b64encode(Path(block[1]).read_bytes()).decode("ascii")
            body.append(
                f"<figure><img src='data:image/png;base64,{data}' alt='"
                f"{html.escape(block[2])}'><figcaption>{html.escape(block[2])}"
                "</figcaption></figure>"
            )
        elif kind == "code":
            body.append(f"<pre>{html.escape(block[1])}</pre>")
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;margin:1em 0;font-size:13px}"
        "td,th{border:1px solid #ccc;padding:3px 6px;text-align:left}"
        "th{background:#f3f3f3}img{max-width:100%}figure{margin:1em 0}"
        "pre{background:#f6f6f6;padding:1em;overflow:auto;font-size:12px}"
    )
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>SkyShield reproduction "
        f"report</title><style>{style}</style></head><body>{''.join(body)}</body></html>\n"
    )
