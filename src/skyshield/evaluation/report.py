"""The reproduction report: figures, summary tables and the paper's claims, in Markdown and
self-contained HTML (images embedded), from the files a ``reproduce`` run wrote."""

from __future__ import annotations

import base64
import csv
import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.evaluation.figures import (
    delta_h_figure,
    grouped_bar_figure,
    learning_curves,
    metric_vs_eps_figure,
    summary_cell,
)
from skyshield.io import atomic_write_text


def _read_csv(path: Path) -> list[dict[str, Any]]:
    with open(path, encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for key, value in row.items():
            try:
                row[key] = float(value)
            except (TypeError, ValueError):
                pass
    return rows


def _mean(summary, method, attack, metric, eps_values):
    vals = [c[f"{metric}_mean"] for e in eps_values
            if (c := summary_cell(summary, method, attack, e)) is not None]
    return float(np.mean(vals)) if vals else math.nan


def evaluate_claims(summary, manifests, calibrations, eps_values) -> list[dict[str, str]]:
    """The paper's claims, each with our numbers and a verdict (rules stated in the row)."""
    claims = []
    # 1. ΔH falls with α and α = 0.5 is dropped.
    gaps: dict[float, list[float]] = {}
    dropped_05 = []
    for m in manifests:
        for row in m["delta_h"]:
            if row["alpha"] > 0 and row["delta_h"] is not None:
                gaps.setdefault(row["alpha"], []).append(row["delta_h"])
            if abs(row["alpha"] - 0.5) < 1e-9:
                dropped_05.append(not row["kept"])
    alphas = sorted(gaps)
    slope = float(np.polyfit(alphas, [np.mean(gaps[a]) for a in alphas], 1)[0]) \
        if len(alphas) >= 2 else math.nan
    ok = slope < 0 and bool(dropped_05) and all(dropped_05)
    measurable = math.isfinite(slope) and bool(dropped_05)
    claims.append({
        "claim": "ΔH falls with α and α = 0.5 is dropped",
        "ours": "ΔH by α: " + ", ".join(f"{a:g}: {np.mean(gaps[a]):.3f}" for a in alphas) +
                f"; slope {slope:.3f}; α = 0.5 dropped in {sum(dropped_05)}/{len(dropped_05)} "
                "seeds",
        "rule": "slope of mean ΔH vs α < 0 and α = 0.5 dropped in every seed",
        "verdict": _verdict(ok, measurable)})
    # 2. W1 grows ~linearly in ε (the DDPG reference's own shift).
    rs = []
    for c in calibrations:
        d = np.asarray(c["shifts"])[:, 0]
        rs.append(float(np.corrcoef(c["schedule"], d)[0, 1]) if np.ptp(d) > 0 else 0.0)
    r = float(np.mean(rs)) if rs else math.nan
    claims.append({"claim": "the W1 value shift grows ~linearly in ε",
                   "ours": f"Pearson r of DDPG's shift vs ε: {r:.3f} (mean over seeds)",
                   "rule": "r ≥ 0.9", "verdict": _verdict(r >= 0.9, math.isfinite(r))})
    # 3. The least-shifted member changes with ε.
    changes = [len(set(c["least_shifted"])) > 1 for c in calibrations]
    claims.append({"claim": "the least-shifted member changes with ε",
                   "ours": "; ".join(" → ".join(c["least_shifted"]) for c in calibrations),
                   "rule": "more than one least-shifted arm over the schedule, every seed",
                   "verdict": _verdict(bool(changes) and all(changes), bool(changes))})
    dts = _pick(summary, "meta DTS (calibrated)")
    baselines = [m for m in ("DDPG", "PR-MDP", "NR-MDP", "AdvDDPG")
                 if summary_cell(summary, m, "none") is not None]
    # 4. ~50% reward over the baselines under PGD.
    if dts and baselines:
        r_dts = _mean(summary, dts, "pgd", "total_reward", eps_values)
        r_base = float(np.mean([_mean(summary, m, "pgd", "total_reward", eps_values)
                                for m in baselines]))
        gain = (r_dts - r_base) / abs(r_base)
        claims.append({"claim": "under PGD the DTS meta-policy gains ~50% reward over the "
                                "baselines",
                       "ours": f"mean reward over ε: DTS {r_dts:.2f}, baselines "
                               f"({', '.join(baselines)}) {r_base:.2f}; gain {gain:+.1%}",
                       "rule": "gain ≥ +25% (half the claim)",
                       "verdict": _verdict(gain >= 0.25, True)})
        # 5. ~5% / ~10% conflict-free episodes over AdvDDPG / PR-MDP.
        for other, claimed in (("AdvDDPG", 0.05), ("PR-MDP", 0.10)):
            if summary_cell(summary, other, "none") is None:
                continue
            diff = _mean(summary, dts, "pgd", "conflict_free", eps_values) - \
                _mean(summary, other, "pgd", "conflict_free", eps_values)
            claims.append({"claim": f"under PGD DTS has ~{claimed:.0%} more conflict-free "
                                    f"episodes than {other}",
                           "ours": f"difference {diff:+.1%} (mean over ε)",
                           "rule": f"difference ≥ {claimed / 2:.1%} (half the claim)",
                           "verdict": _verdict(diff >= claimed / 2, True)})
    # 6. DTS is the safest sampler at ε 2.0 / 2.5.
    samplers = sorted({r["method"] for r in summary if r["method"].startswith("meta ") and
                       r["method"].endswith("(calibrated)")})
    high = [e for e in eps_values if e >= 2.0] or eps_values[-1:]
    if dts and len(samplers) > 1:
        scores = {s: _mean(summary, s, "pgd", "conflict_free", high) for s in samplers}
        best = max(scores, key=scores.get)
        claims.append({"claim": "DTS is the safest sampler at ε 2.0 / 2.5",
                       "ours": ", ".join(f"{s.split()[1]} {v:.0%}" for s, v in scores.items())
                               + f" conflict-free at ε ∈ {high}",
                       "rule": "DTS has the highest conflict-free rate (ties count)",
                       "verdict": _verdict(scores[dts] >= max(scores.values()), True)})
    # 7. DTS is best under GNSS spoofing.
    if dts and summary_cell(summary, dts, "gnss-constant") is not None:
        methods = sorted({r["method"] for r in summary if r["attack"] == "gnss-constant" and
                          "hindsight" not in r["method"]})
        scores = {m: summary_cell(summary, m, "gnss-constant")["total_reward_mean"]
                  for m in methods}
        best = max(scores, key=scores.get)
        claims.append({"claim": "DTS is the best method under GNSS spoofing",
                       "ours": f"best: {best} ({scores[best]:.2f}); DTS {scores[dts]:.2f}",
                       "rule": "DTS has the highest mean reward under constant spoofing",
                       "verdict": _verdict(best == dts, True)})
    return claims


def _pick(summary, name):
    return name if any(r["method"] == name for r in summary) else None


def _verdict(ok: bool, measurable: bool) -> str:
    if not measurable:
        return "not measurable"
    return "confirmed" if ok else "not confirmed"


def write_report(out: Path, stages: dict[str, Any]) -> list[str]:
    """Figures, ``report.md`` and ``report.html`` for a finished reproduction in ``out``."""
    out = Path(out)
    run = json.loads((out / "run.json").read_text())
    summary = _read_csv(out / "results" / "summary.csv")
    seeds = run["seeds"]
    manifests = [json.loads((out / f"seed{s}" / "ensemble" / "manifest.json").read_text())
                 for s in seeds]
    calibrations = [json.loads((out / f"seed{s}" / "calibration" / "calibration.json")
                               .read_text()) for s in seeds]
    eps_values = sorted({r["eps"] for r in summary if r["attack"] == "pgd"})
    figures = out / "figures"
    blocks: list[tuple] = []
    # ---- training
    curves: dict[str, list[list[float]]] = {}
    for s, manifest in zip(seeds, manifests, strict=True):
        for member in manifest["members"]:
            label = "DDPG" if member["algorithm"] == "ddpg" else f"AR-DDPG α={member['alpha']:g}"
            rows = _read_csv(out / f"seed{s}" / "ensemble" / member["directory"] / "episodes.csv")
            curves.setdefault(label, []).append([r["reward"] for r in rows])
    explo = run["train"]["exploration_episodes"]
    paths = [learning_curves(curves, figures / "fig5_learning_curves.png", explo)]
    gap_rows = []
    for alpha in sorted({row["alpha"] for m in manifests for row in m["delta_h"]}):
        values = [row["delta_h"] for m in manifests for row in m["delta_h"]
                  if row["alpha"] == alpha and row["delta_h"] is not None]
        kept = all(row["kept"] for m in manifests for row in m["delta_h"] if row["alpha"] == alpha)
        gap_rows.append({"alpha": alpha, "delta_h": float(np.mean(values)) if values else None,
                         "kept": kept})
    paths.append(delta_h_figure(gap_rows, run["train"]["entropy_threshold"],
                                figures / "fig6_delta_h.png"))
    # ---- results figures
    methods = sorted({r["method"] for r in summary})
    singles = [m for m in methods if not m.startswith("meta ")]
    dts = [m for m in methods if m.startswith("meta DTS")]
    main_methods = [m for m in singles if "hindsight" not in m] + dts + \
        [m for m in methods if "hindsight" in m]
    samplers = [m for m in methods if m.startswith("meta ")]
    if eps_values:
        paths += [
            metric_vs_eps_figure(summary, "total_reward", "episode reward", main_methods,
                                 figures / "fig10_reward_pgd.png"),
            metric_vs_eps_figure(summary, "conflicts", "conflicts per episode", main_methods,
                                 figures / "fig11_conflicts_pgd.png"),
            metric_vs_eps_figure(summary, "conflict_free", "conflict-free episodes (%)",
                                 main_methods, figures / "fig12_conflict_free_pgd.png",
                                 scale=100.0),
        ]
        high = [e for e in eps_values if e >= 2.0] or eps_values[-1:]
        paths.append(grouped_bar_figure(
            summary, "conflict_free", "conflict-free episodes (%)", samplers,
            [("pgd", e) for e in high], [f"PGD ε = {e:g}" for e in high],
            figures / "fig9_sampler_ablation.png", "Sampler ablation under PGD", scale=100.0))
    gnss = [a for a in ("gnss-constant", "gnss-drift") if any(r["attack"] == a for r in summary)]
    if gnss:
        paths.append(grouped_bar_figure(
            summary, "total_reward", "episode reward", main_methods, [(a, 0.0) for a in gnss],
            gnss, figures / "fig13_reward_gnss.png", "Rewards under GNSS spoofing"))
    claims = evaluate_claims(summary, manifests, calibrations, eps_values)
    trajectories = trajectory_figures(out, run, eps_values)

    blocks += [("h", 1, "SkyShield reproduction report"),
               ("p", f"Preset **{run['preset']}**, training seeds {seeds}, "
                     f"{run['eval']['episodes']} test episodes per cell in the "
                     f"'{run['eval']['scenario']}' scenario (episode seeds from "
                     f"{run['eval']['episode_seed']}), PGD ε ∈ {eps_values}, "
                     f"{run['eval']['pgd_steps']} PGD steps. skyshield {run['skyshield']}, "
                     f"Python {run['python']}, NumPy {run['numpy']}, torch {run['torch']}; "
                     f"executor {run['executor']} × {run['workers']}."),
               ("table", ["stage", "wall time (s)"],
                [[k, f"{v.get('wall_s', 0):.1f}"] for k, v in stages.items()]),
               ("h", 2, "The paper's claims"),
               ("table", ["claim", "our numbers", "rule", "verdict"],
                [[c["claim"], c["ours"], c["rule"], c["verdict"]] for c in claims]),
               ("h", 2, "Training (Figs 5, 6)"),
               ("img", paths[0], "Learning curves (band: ±1 sd across seeds, or the rolling sd)"),
               ("img", paths[1], "Reward-entropy gap ΔH vs α"),
               ("table", ["α", "ΔH (mean over seeds)", "kept"],
                [[f"{r['alpha']:g}", "n/a" if r["delta_h"] is None else f"{r['delta_h']:.3f}",
                  "yes" if r["kept"] else "no"] for r in gap_rows]),
               ("h", 2, "Calibration (Figs 7, 8)")]
    for s, c in zip(seeds, calibrations, strict=True):
        blocks.append(("table", ["ε", *c["arms"], "least shifted"],
                       [[f"{e:g}", *(f"{x:.3f}" for x in d), best] for e, d, best in
                        zip(c["schedule"], c["shifts"], c["least_shifted"], strict=True)]))
        blocks.append(("p", f"Seed {s}: W1 shift per arm. Final calibration regret: " +
                       ", ".join(f"{k} {v:.1f}" for k, v in c["final_regret"].items())))
        cal = out / f"seed{s}" / "calibration"
        blocks += [("img", cal / "fig7_value_distributions.png", f"Seed {s}: Fig 7"),
                   ("img", cal / "fig8_shift_vs_eps.png", f"Seed {s}: Fig 8"),
                   ("img", cal / "regret.png", f"Seed {s}: cumulative regret")]
    blocks.append(("h", 2, "Results (Figs 9–13)"))
    for p in paths[2:]:
        blocks.append(("img", p, p.stem.replace("_", " ")))
    if trajectories:
        blocks.append(("h", 3, f"One episode per method under PGD ε = {max(eps_values):g} "
                               "(seed 0, first test episode)"))
        blocks += [("img", p, label) for label, p in trajectories]
        paths += [p for _, p in trajectories]
    for attack in ("none", "pgd", *gnss):
        cells = [r for r in summary if r["attack"] == attack]
        if not cells:
            continue
        blocks.append(("h", 3, f"Attack: {attack}"))
        blocks.append(("table", ["method", "ε", "n", "reward (95% CI)", "conflict-free",
                                 "conflicts", "min separation"],
                       [[r["method"], f"{r['eps']:g}", f"{r['n']:.0f}",
                         f"{r['total_reward_mean']:.2f} [{r['total_reward_low']:.2f}, "
                         f"{r['total_reward_high']:.2f}]",
                         f"{100 * r['conflict_free_mean']:.0f}% "
                         f"[{100 * r['conflict_free_low']:.0f}, "
                         f"{100 * r['conflict_free_high']:.0f}]",
                         f"{r['conflicts_mean']:.2f}", f"{r['min_separation_mean']:+.2f}"]
                        for r in sorted(cells, key=lambda r: (r["eps"], r["method"]))]))
    blocks.append(("h", 2, "Run configuration"))
    blocks.append(("code", json.dumps({"train": run["train"], "eval": run["eval"]}, indent=2)))
    md = atomic_write_text(out / "report.md", _markdown(blocks, out))
    page = atomic_write_text(out / "report.html", _html(blocks))
    return [str(p) for p in paths] + [str(md), str(page)]


def trajectory_figures(out: Path, run: dict[str, Any], eps_values) -> list[tuple[str, Path]]:
    """3D trajectories of the first test episode of seed 0 under the strongest PGD, for DDPG,
    AdvDDPG, PR-MDP and the calibrated DTS meta-policy (those present)."""
    if not eps_values:
        return []
    from skyshield.agents.policy import TrainedAgent
    from skyshield.attacks import AttackedPolicy, PGDAttack
    from skyshield.envs.render import plot_trajectory, save_figure
    from skyshield.evaluation.reproduce import ensemble_members
    from skyshield.evaluation.rollout import rollout
    from skyshield.meta.policy import build_meta_policy

    ev, seed = run["eval"], run["seeds"][0]
    root = out / f"seed{seed}"
    reference, members = ensemble_members(root / "ensemble")
    methods: dict[str, Any] = {"DDPG": reference}
    for name, label in (("adv-ddpg", "AdvDDPG"), ("pr-mdp", "PR-MDP")):
        if (root / "baselines" / name / "agent.json").is_file():
            methods[label] = TrainedAgent.load(root / "baselines" / name)
    calibration = json.loads((root / "calibration" / "calibration.json").read_text())
    if "dts" in calibration["posteriors"]:
        methods["meta DTS (calibrated)"] = build_meta_policy(
            reference, members, posterior=calibration["posteriors"]["dts"],
            switch_every=ev["switch_every"], seed=seed)
    eps = max(eps_values)
    figures = []
    for label, policy in methods.items():
        attack = PGDAttack(eps, steps=ev["pgd_steps"], seed=seed)
        target = policy if isinstance(policy, TrainedAgent) else reference
        _, trajectories = rollout(AttackedPolicy(policy, attack, target=target),
                                  ev["scenario"], [ev["episode_seed"]], capture=True)
        trajectory = trajectories[0]
        trajectory.title = f"{label}, PGD ε = {eps:g}: " + trajectory.title.split(": ", 1)[-1]
        slug = label.lower().replace(" ", "-").replace("(", "").replace(")", "")
        figures.append((label, save_figure(plot_trajectory(trajectory),
                                           out / "figures" / f"trajectory_{slug}.png")))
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
            lines += ["| " + " | ".join(str(c).replace("|", "/") for c in row) + " |"
                      for row in rows]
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
            rows = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) +
                           "</tr>" for row in block[2])
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif kind == "img":
            data = base64.b64encode(Path(block[1]).read_bytes()).decode("ascii")
            body.append(f"<figure><img src='data:image/png;base64,{data}' alt='"
                        f"{html.escape(block[2])}'><figcaption>{html.escape(block[2])}"
                        "</figcaption></figure>")
        elif kind == "code":
            body.append(f"<pre>{html.escape(block[1])}</pre>")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
             "table{border-collapse:collapse;margin:1em 0;font-size:13px}"
             "td,th{border:1px solid #ccc;padding:3px 6px;text-align:left}"
             "th{background:#f3f3f3}img{max-width:100%}figure{margin:1em 0}"
             "pre{background:#f6f6f6;padding:1em;overflow:auto;font-size:12px}")
    return ("<!doctype html><html><head><meta charset='utf-8'><title>SkyShield reproduction "
            f"report</title><style>{style}</style></head><body>{''.join(body)}</body></html>\n")
